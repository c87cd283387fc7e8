"""The surgical pipeline: JIGSAWS kinematics as a continuous MDP with known physics.

State ``x``: the slave arms' (PSML, PSMR) positions, rotation matrices, linear and angular
velocities and grippers, 2 x 19 = 38 numbers as in the seed paper (``StateSpec`` selects
other columns). Action: the per-frame linear and angular accelerations of both arms,

    a_t = (v_{t+1} - v_t) / dt,    alpha_t = (w_{t+1} - w_t) / dt        (12 numbers),

standardised and clustered with mini-batch k-means into ``n_actions`` centroids over the
frames of the trials given (the evaluation's default: each model's own training trials,
``JigsawsConfig.vocabulary``); no skill label is used, as the paper builds its dynamics
from unlabelled data. The physics over ``dt = 1/30`` s is affine in the action
(``SurgicalPhysics``):

    p' = p + v dt + a dt^2 / 2,   v' = v + a dt,   w' = w + alpha dt,
    R' = exp([w]x dt) R  (the current w, so R' depends on x only),   gripper carried,

so ``Q*(x, a) = f(g(x) + G u_a)`` (eq. 6) takes the factored fast path of
``vrirl.dynamics``. ``SurgicalModel`` bundles the state spec, the action set, the physics
and the VR function fitted by maximum likelihood (eqs. 9, 11), and scores trials: negative
log-likelihood per frame beside a state-free baseline (the expert action frequencies),
top-k hit rates, the distance between predicted and observed accelerations, and per-frame
alarms where an action is improbable under the expert model.

Modules, each importing only those above it:

    state.py        StateSpec, DT; a trial's states and accelerations
    actions.py      ActionSpace; fit_action_space (k-means over accelerations)
    physics.py      expm_so3; SurgicalPhysics (the affine transition model)
    config.py       SurgicalConfig; its JSON form
    scoring.py      TrialScore; per-trial scoring and its summary
    persistence.py  save / load of a pipeline folder
    gestures.py     one VR function per gesture of the transcriptions; scores per gesture
    model.py        SurgicalModel: build, fit, and the calls into scoring and persistence
    residual.py     physics_residual: the physics with a learned correction, held-out NLL
"""

from vrirl.surgical.actions import ActionSpace, fit_action_space
from vrirl.surgical.config import SurgicalConfig
from vrirl.surgical.config import config_dict as _config_dict  # noqa: F401
from vrirl.surgical.model import SurgicalModel
from vrirl.surgical.persistence import FORMAT as _FORMAT  # noqa: F401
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
