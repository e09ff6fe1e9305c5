"""Many processes, one run: JAX's multi-controller data parallelism across hosts and GPUs.

Every process runs the same program on its own devices; :func:`initialize` joins them into one
process group (``jax.distributed``) and :func:`global_mesh` spans every process' devices, so that
:func:`mpchgg_jax.rl.train.make_train` given that mesh splits the B envs, the replay buffer's
episodes and each learner batch across all of them, the networks replicated (data-parallel
gradients, all-reduced by XLA). HGG's trajectory pool is replicated state: the cycle's episodes,
split across processes, are gathered into it inside the compiled cycle, so the matching sees the
whole pool and every process picks the same goals. Process 0 writes the logs and the policies;
the checkpoints are written by every process together (each its own part of the buffer, into a
folder all of them see) and read back onto the same number of processes.

    cfg = DistributedConfig.from_env()       # JAX_* or SLURM_* variables, flags over them
    initialize(cfg)                          # before JAX's first computation
    mesh = global_mesh()                     # every process' devices, axis "data"

Where the settings come from (the first one set wins): the fields of :class:`DistributedConfig`
(``mpchgg train --distributed --cluster.coordinator host:port ...``), then
``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID`` /
``JAX_LOCAL_DEVICE_IDS``, then SLURM's ``SLURM_NTASKS`` / ``SLURM_PROCID`` / ``SLURM_LOCALID``
and the first host of ``SLURM_STEP_NODELIST`` (else ``SLURM_JOB_NODELIST`` / ``SLURM_NODELIST``)
with the port of :func:`slurm_port` (``JAX_COORDINATOR_PORT`` to choose it), as JAX itself reads them.

A process that dies stops the others: the coordinator (in process 0) notices missed heartbeats
after ``heartbeat_timeout_s`` and tells the survivors, which end with an error; if process 0
itself dies, the others lose the coordinator and end the same way. The timeout is a trade: too
short and a long pause (a slow compile on a loaded host) is taken for a death.

On CPUs the processes' collectives go over Gloo (TCP). Its listener binds to the address
``collectives_host`` names, by default the coordinator's host when that is a loopback address
(everything on one machine), else the address of this host's name (Gloo's own choice).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import re
import socket


def slurm_port(environ=os.environ) -> int:
    """The coordinator port when the address comes from SLURM's node list: JAX_COORDINATOR_PORT,
    else JAX's own choice, one per job in [61440, 65535] (SLURM_JOB_ID mod 4096), else 61440."""
    if environ.get("JAX_COORDINATOR_PORT"):
        return _int_env(environ, "JAX_COORDINATOR_PORT")
    job = environ.get("SLURM_JOB_ID", "")
    return 65535 - 2 ** 12 + 1 + (int(job) % 2 ** 12 if job.isdigit() else 0)


class DistributedError(ValueError):
    """The process group cannot be formed as set (a missing setting, a second initialisation)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class DistributedConfig:
    """The process group of a multi-process run; unset fields come from the environment (see the
    module docstring)."""

    coordinator: str | None = None
    """host:port of the coordinator, which process 0 starts (JAX_COORDINATOR_ADDRESS; under SLURM the
    first node of the step, see slurm_port)."""
    num_processes: int | None = None
    """How many processes take part (JAX_NUM_PROCESSES, SLURM_NTASKS)."""
    process_id: int | None = None
    """This process' rank in [0, num_processes) (JAX_PROCESS_ID, SLURM_PROCID)."""
    local_device_ids: tuple[int, ...] | None = None
    """The accelerator ids this process uses (JAX_LOCAL_DEVICE_IDS). Default: JAX's, which under
    SLURM is one GPU per task (the task's SLURM_LOCALID among the GPUs of its node), else all it sees."""
    heartbeat_timeout_s: int = 30
    """Seconds without a heartbeat after which a process counts as dead and the others stop
    (JAX's default is 100)."""
    initialization_timeout_s: int = 300
    """Seconds to wait for every process to join."""
    bind_address: str | None = None
    """host:port the coordinator listens on (process 0). Default: the coordinator address itself
    (never every interface); set it where this host's name resolves to a loopback address."""
    collectives_host: str | None = None
    """CPU only: the address the Gloo collectives listen on. Default: the coordinator's host when
    that is a loopback address, else Gloo's choice (the address of this host's name)."""

    def __post_init__(self):
        if self.num_processes is not None and self.num_processes < 1:
            raise ValueError(f"num_processes must be >= 1, got {self.num_processes!r}")
        if self.process_id is not None and self.process_id < 0:
            raise ValueError(f"process_id must be >= 0, got {self.process_id!r}")
        if self.num_processes is not None and self.process_id is not None \
                and self.process_id >= self.num_processes:
            raise ValueError(f"process_id {self.process_id} must be below num_processes {self.num_processes}")
        if self.heartbeat_timeout_s < 1:
            raise ValueError(f"heartbeat_timeout_s must be >= 1, got {self.heartbeat_timeout_s!r}")
        if self.initialization_timeout_s < 1:
            raise ValueError(f"initialization_timeout_s must be >= 1, got {self.initialization_timeout_s!r}")
        for name in ("coordinator", "bind_address"):
            value = getattr(self, name)
            if value is not None:
                _split_address(value, name)

    @classmethod
    def from_env(cls, environ=os.environ, **fields) -> DistributedConfig:
        """A config of ``fields`` with the unset ones read from ``environ`` (JAX_*, then SLURM_*)."""
        return cls(**fields).resolve(environ)

    def resolve(self, environ=os.environ) -> DistributedConfig:
        """This config with its unset coordinator, process count, rank and local devices read from
        ``environ``; a DistributedError names what is still missing."""
        slurm = "SLURM_PROCID" in environ and "SLURM_NTASKS" in environ
        coordinator = self.coordinator or environ.get("JAX_COORDINATOR_ADDRESS") or None
        if coordinator is None and slurm:
            nodes = environ.get("SLURM_STEP_NODELIST") or environ.get("SLURM_JOB_NODELIST") \
                or environ.get("SLURM_NODELIST")
            if nodes:
                coordinator = f"{first_host(nodes)}:{slurm_port(environ)}"
        num = self.num_processes
        if num is None:
            num = _int_env(environ, "JAX_NUM_PROCESSES") if "JAX_NUM_PROCESSES" in environ else \
                (_int_env(environ, "SLURM_NTASKS") if slurm else None)
        rank = self.process_id
        if rank is None:
            rank = _int_env(environ, "JAX_PROCESS_ID") if "JAX_PROCESS_ID" in environ else \
                (_int_env(environ, "SLURM_PROCID") if slurm else None)
        local = self.local_device_ids
        if local is None and environ.get("JAX_LOCAL_DEVICE_IDS"):
            local = tuple(int(x) for x in environ["JAX_LOCAL_DEVICE_IDS"].split(","))
        missing = [name for name, v in (("coordinator", coordinator), ("num_processes", num),
                                        ("process_id", rank)) if v is None]
        if missing:
            raise DistributedError(
                f"a distributed run needs {', '.join(missing)}: pass --cluster.{missing[0].replace('_', '-')}, "
                "set JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, or launch it with srun "
                "under SLURM")
        return dataclasses.replace(self, coordinator=coordinator, num_processes=num, process_id=rank,
                                   local_device_ids=local)


class ProcessLost(RuntimeError):
    """A collective with the other processes failed mid-run: most likely one of them died."""


def lost_process_error(error: BaseException) -> ProcessLost:
    """The error a process of a broken group raises instead of XLA's (the first line of which it quotes)."""
    import jax
    first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
    n = jax.process_count()
    return ProcessLost(f"process {jax.process_index()} of {n} stopped: a collective with the other processes failed, "
                       f"most likely because another process died (see its log); the checkpoints written so far "
                       f"are kept: resume with --resume on {n} processes. XLA said: {first}")


def _int_env(environ, name: str) -> int:
    try:
        return int(environ[name])
    except ValueError:
        raise DistributedError(f"{name}={environ[name]!r} is not an integer") from None


def _split_address(address: str, name: str = "address") -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{name} must be host:port, got {address!r}")
    return host.strip("[]"), int(port)


def first_host(nodelist: str) -> str:
    """The first host of a SLURM node list: ``node[01-03,07],gpu2`` → ``node01``; ``a,b`` → ``a``."""
    nodelist = nodelist.strip()
    m = re.match(r"([^,\[]+)(?:\[([^\]]+)\])?", nodelist)
    if m is None or not m.group(1):
        raise DistributedError(f"cannot read a host from the SLURM node list {nodelist!r}")
    prefix, ranges = m.group(1), m.group(2)
    if ranges is None:
        return prefix
    return prefix + ranges.split(",")[0].split("-")[0]


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def initialize(cfg: DistributedConfig) -> DistributedConfig:
    """Join this process to the group (``jax.distributed.initialize``); call it before JAX runs
    anything. Returns the config as resolved. On the CPU, the Gloo collectives are set up to
    listen on ``collectives_host`` (see the module docstring)."""
    import jax
    from jax._src import distributed as jax_distributed
    from jax._src import xla_bridge

    cfg = cfg.resolve()
    if jax_distributed.global_state.client is not None:
        raise DistributedError("jax.distributed is initialised already in this process")
    if xla_bridge.backends_are_initialized():
        raise DistributedError("JAX has started its backends already: initialise the process group "
                               "before the first JAX computation")
    host, _ = _split_address(cfg.coordinator, "coordinator")
    jax.distributed.initialize(coordinator_address=cfg.coordinator, num_processes=cfg.num_processes,
                               process_id=cfg.process_id,
                               local_device_ids=None if cfg.local_device_ids is None else list(cfg.local_device_ids),
                               initialization_timeout=cfg.initialization_timeout_s,
                               heartbeat_timeout_seconds=cfg.heartbeat_timeout_s,
                               coordinator_bind_address=cfg.bind_address or cfg.coordinator)
    gloo_host = cfg.collectives_host or (host if _is_loopback(host) else None)
    if gloo_host is not None and _cpu_collectives_are_gloo():
        _listen_gloo_on(gloo_host)
    return cfg


def _cpu_collectives_are_gloo() -> bool:
    import jax
    return getattr(jax.config, "jax_cpu_collectives_implementation", "gloo") == "gloo"


def _listen_gloo_on(host: str) -> None:
    """Replace JAX's CPU backend factory by one whose Gloo collectives bind to ``host`` (JAX's own
    lets Gloo pick the address of the host's name). Needs a JAX that has not made its CPU backend
    yet."""
    from jax._src import distributed as jax_distributed
    from jax._src import xla_bridge
    from jax._src.lib import _jax

    socket.getaddrinfo(host, None)  # an unknown name fails here, not inside XLA

    def make_cpu_client():
        collectives = _jax.make_gloo_tcp_collectives(distributed_client=jax_distributed.global_state.client,
                                                     hostname=host)
        return xla_bridge.make_cpu_client(collectives=collectives)

    xla_bridge.register_backend_factory("cpu", make_cpu_client, priority=0, fail_quietly=False)


def is_initialized() -> bool:
    """Whether this process belongs to a process group of :func:`initialize`."""
    from jax._src import distributed as jax_distributed
    return jax_distributed.global_state.client is not None


def process_index() -> int:
    import jax
    return jax.process_index()


def process_count() -> int:
    import jax
    return jax.process_count()


def is_main_process() -> bool:
    """Process 0: the one that writes logs and policy files (True without a process group)."""
    return process_index() == 0


def global_mesh():
    """A 1-D data mesh (axis ``"data"``) over every process' devices, grouped by process."""
    import jax

    from mpchgg_jax.runtime.sharding import data_mesh
    devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    return data_mesh(devices)


def barrier(name: str, timeout_s: int = 600) -> None:
    """Wait until every process reaches ``barrier(name)`` (through the coordinator, no device
    computation); a no-op in a single process."""
    from jax._src import distributed as jax_distributed
    client = jax_distributed.global_state.client
    if client is None or process_count() == 1:
        return
    client.wait_at_barrier(f"mpchgg_jax:{name}", timeout_in_ms=int(timeout_s * 1000))
