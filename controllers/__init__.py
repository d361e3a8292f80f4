"""The paper's controller: layered virtual-leader DMPC, one local problem per robot, solved
by a compiled box-constrained SQP and updated Gauss-Seidel through the layers.

``DMPCPolicy.from_env(env, DMPCConfig(...))`` is the entry point; the modules, top down:
``policy`` (with ``infos``, which reads and checks the env's infos, and ``stats``, running
solver statistics in constant memory) -> ``dmpc`` (team, message bus) -> ``local`` (solve
one problem) -> ``cost`` (the local cost and its gradient) / ``sqp`` and ``boxqp`` (the
generic solver) -> ``problem`` and ``config`` (data).
"""

from controllers.config import DMPCConfig
from controllers.dmpc import DMPCTeam
from controllers.policy import DMPCPolicy

__all__ = ["DMPCConfig", "DMPCPolicy", "DMPCTeam"]
