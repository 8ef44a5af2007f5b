"""Studies built from many runs: the reproduction report, the method comparison and the noise
study, with the configs they run by default."""
