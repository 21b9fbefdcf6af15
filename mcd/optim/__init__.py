"""Optimisers shared by the fitting stages: the batched L-BFGS of Stage 1
(:mod:`mcd.optim.lbfgs`) and the chunked Adam loop of Stages 2, 3 and the baselines
(:mod:`mcd.optim.loop`)."""
