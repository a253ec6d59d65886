"""Trial files (HDF5), dataset index, parallel collection and LeRobot export."""
from twin.data.dataset import TrialIndex, TrialRecord, find_trials
from twin.core.trial import (ContactLog, SimState, Trial, TrialError, TrialInfo, TrialMeta, read_info, read_meta,
                             read_trial, write_trial)

__all__ = ["ContactLog", "SimState", "Trial", "TrialError", "TrialIndex", "TrialInfo", "TrialMeta", "TrialRecord",
           "find_trials", "read_info", "read_meta", "read_trial", "write_trial"]
