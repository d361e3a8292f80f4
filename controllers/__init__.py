"""The paper's controller: layered virtual-leader DMPC, one local problem per robot, solved
by a compiled box-constrained SQP (``controllers.cost``, ``controllers.sqp``)."""

from controllers.config import DMPCConfig

__all__ = ["DMPCConfig"]
