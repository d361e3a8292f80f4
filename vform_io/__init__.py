"""vform_io: the floor every layer may stand on for writing files safely (standard library
only; see :mod:`vform_io.paths`)."""

from vform_io.paths import OutputFolderError, check_writable_folder

__all__ = ["OutputFolderError", "check_writable_folder"]
