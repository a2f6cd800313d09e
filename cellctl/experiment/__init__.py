"""The paper's study on the simulated cell (``cellctl experiment paper``): teaching, Table I,
Fig. 7 through the full supervisor, sweeps, and the no-learning baselines scored on the same
heads and poses. See docs/experiment.md."""
