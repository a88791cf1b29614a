"""The study that reproduces the paper's Tables 1 and 2: job graph (plan), runner, stage executors, tables."""
