"""The paper's controller: layered virtual-leader DMPC, one local problem per robot, solved
by a compiled box-constrained SQP and updated Gauss-Seidel through the layers.

``DMPCPolicy.from_env(env, DMPCConfig(...))`` is the entry point; the modules, top down:
``policy`` (with ``infos``, which reads and checks the env's infos, and ``stats``, running
solver statistics in constant memory) -> ``dmpc`` (team; ``bus``, the array-backed message
bus; ``batch``, the whole step in one compiled call, over ``packing`` / ``packed``, the
problem data of every robot in arrays) -> ``local`` (solve one problem) -> ``cost`` (the
local cost and its gradient) / ``sqp`` and ``boxqp`` (the generic solver) -> ``problem``
and ``config`` (data). The other architectures (centralised MPC, Jacobi, flat) are in
``architectures`` and ``central`` (with ``joint_cost`` / ``joint_kernel``); the DMPC as a
safety shield for any other policy (its commands filtered through each robot's local
problem, the tracking replaced by a pull toward them) in ``shield`` (with ``shield_cost``).
"""

from controllers.config import DMPCConfig
from controllers.dmpc import DMPCTeam
from controllers.policy import DMPCPolicy

__all__ = ["DMPCConfig", "DMPCPolicy", "DMPCTeam"]
