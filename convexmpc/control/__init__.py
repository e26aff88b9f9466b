"""The MPC problem description and the controllers: LMPC, LTV-MPC, the SQP algorithm, NLMPC, NN-MPC."""
