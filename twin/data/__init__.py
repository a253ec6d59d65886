"""Trial files (HDF5), datasets, normaliser and LeRobot export."""
from twin.data.trial import ContactLog, SimState, Trial, TrialError, TrialMeta, read_meta, read_trial, write_trial

__all__ = ["ContactLog", "SimState", "Trial", "TrialError", "TrialMeta", "read_meta", "read_trial", "write_trial"]
