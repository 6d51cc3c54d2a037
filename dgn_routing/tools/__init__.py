"""Tools over the core and the learners: evaluation, experiments, figures, benchmark helpers,
and the analysis of recordings. No rclpy."""
