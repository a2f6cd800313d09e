"""The supervisor: the cell's state machine run from asyncio, one job per module.

- :mod:`~cellctl.supervisor.runner` — :class:`Supervisor`: the machine runner, the operator's
  verbs, the session's background tasks;
- :mod:`~cellctl.supervisor.phases` — the phases of one cycle, in the paper's order;
- :mod:`~cellctl.supervisor.tactile` — every tactile sample recorded, the second line behind
  the bridge's edge stop, the frozen-stream watchdog, the grip guard while holding;
- :mod:`~cellctl.supervisor.cycle` — one cycle's record, the policy it asks;
- :mod:`~cellctl.supervisor.assembly` — a supervisor from a config: policy, recording, service.

The skills it shares with teaching (scene, motion, device ports) are in ``cellctl.skills``.
"""

from cellctl.settings import recording_dir
from cellctl.skills.devices import ArmLike, CameraLike, HandLike, PresenceSource
from cellctl.skills.motion import release_drop
from cellctl.skills.scene import FeaturesLike
from cellctl.supervisor.assembly import build, load_policy, serve
from cellctl.supervisor.cycle import Cycle, GraspActionLike, PhaseTimeout, PolicyLike
from cellctl.supervisor.runner import Supervisor
from cellctl.supervisor.tactile import HoldGuard, SecondLineWatch, TactileMonitor

# the names this module had before it became a package
PresenceLike = PresenceSource
_Watch = SecondLineWatch

__all__ = ["ArmLike", "CameraLike", "Cycle", "FeaturesLike", "GraspActionLike", "HandLike",
           "HoldGuard", "PhaseTimeout", "PolicyLike", "PresenceLike", "SecondLineWatch",
           "Supervisor", "TactileMonitor", "build", "load_policy", "recording_dir",
           "release_drop", "serve"]
