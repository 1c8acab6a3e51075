"""Everything above the nodes: the in-memory engine, the cluster launcher, the recorder and run
database, faults and fuzzing, the study and its plots, the viewer."""
