"""vform_model: what the simulator and the controller share, and nothing else.

The formation (its V geometry, layered virtual-leader topology and slot offsets), the
planar geometry of omnidirectional robots (angle wrap, body and world frames, the Euler
model of the paper's eq. 12), the rule that the formation has reached its goal (the env's
termination and the metrics' goal time), the checks every config applies to its values,
and the policy protocol every controller and baseline implements (:mod:`vform_model.policy`).
numpy and numba only: importing it loads neither the simulator (pymunk) nor pettingzoo, so
``controllers`` can depend on it alone.
"""

from vform_model.formation import MAX_ROBOTS, Formation, FormationSpec
from vform_model.policy import Policy
from vform_model.rules import formation_at_goal

__all__ = ["MAX_ROBOTS", "Formation", "FormationSpec", "Policy", "formation_at_goal"]
