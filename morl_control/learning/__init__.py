"""The learner: vector Q per stage fitted backwards with L-BFGS, exploration, checkpoints, evaluation against
the oracle."""
