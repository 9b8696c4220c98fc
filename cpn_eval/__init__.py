"""cpn_eval: contact sampling, GraspDetector, scorers, the simulated Panda arm and clutter evaluation."""
