"""What the results look like on disk: the markdown tables, PNG plots and report files of SAFE's
evaluation, the baselines, the three axes and the online replay (reading result types, measuring
nothing)."""
