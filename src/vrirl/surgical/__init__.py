"""The surgical pipeline: JIGSAWS kinematics as a continuous MDP with known physics."""

from vrirl.surgical.actions import ActionSpace, fit_action_space
from vrirl.surgical.config import SurgicalConfig
from vrirl.surgical.config import config_dict as _config_dict  # noqa: F401
from vrirl.surgical.model import _FORMAT as _FORMAT
from vrirl.surgical.model import SurgicalModel
from vrirl.surgical.physics import SurgicalPhysics, expm_so3
from vrirl.surgical.physics import _skew as _skew
from vrirl.surgical.scoring import TrialScore
from vrirl.surgical.state import _ACTION_FIELDS as _ACTION_FIELDS
from vrirl.surgical.state import DT, StateSpec, trial_accelerations, trial_pairs, trial_states

# The underscored names above are the single-module vrirl.surgical's private names, still
# importable from here; __all__ lists the public ones.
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
