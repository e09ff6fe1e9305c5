"""The evaluation: the policies of HGG, MPC and MPC-HGG, the episode runner, the paper's
protocol and its scores, the study, the report."""
