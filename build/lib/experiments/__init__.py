"""The main job, evaluation, the paper's scenarios, the real-data study and benchmarks."""
