"""The surgical pipeline: JIGSAWS kinematics as a continuous MDP with known physics."""

from vrirl.surgical.actions import ActionSpace, fit_action_space
from vrirl.surgical.model import _FORMAT as _FORMAT
from vrirl.surgical.model import SurgicalConfig, SurgicalModel, TrialScore
from vrirl.surgical.model import _config_dict as _config_dict
from vrirl.surgical.physics import SurgicalPhysics, expm_so3
from vrirl.surgical.physics import _skew as _skew
from vrirl.surgical.state import _ACTION_FIELDS as _ACTION_FIELDS
from vrirl.surgical.state import DT, StateSpec, trial_accelerations, trial_pairs, trial_states

__all__ = [
    "DT",
    "ActionSpace",
    "StateSpec",
    "SurgicalConfig",
    "SurgicalModel",
    "SurgicalPhysics",
    "TrialScore",
    "expm_so3",
    "fit_action_space",
    "trial_accelerations",
    "trial_pairs",
    "trial_states",
]
