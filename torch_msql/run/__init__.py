"""Running a learner from a config: the schema and its checks, building the problem and the
learner, the driver with checkpoints and TensorBoard, the run folder, the summary, online mode and
exit handling."""
