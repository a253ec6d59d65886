"""Running trials: one trial task (`tasks`), the paper's plans (`plan`), the parallel, resumable
collection engine over processes or Ray (`collect`), evaluation campaigns (`campaigns`) and the
verbs `twin run`, `twin eval` and `twin collect` (`cli`)."""
