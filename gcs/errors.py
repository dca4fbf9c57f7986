"""The exception hierarchy: one base, one subclass per area.

Messages say what was expected and what came, so that a log line is enough to act on.
"""


class GcsError(Exception):
    """Base of every error gcs raises on purpose."""


class ConfigError(GcsError):
    """A configuration file or value is invalid."""


class ProtocolError(GcsError):
    """Bytes from or for a drone do not follow its wire protocol."""


class VideoError(GcsError):
    """A video stream cannot be split or decoded."""


class SimError(GcsError):
    """The simulator was asked for something it cannot do."""


class VisionError(GcsError):
    """A vision step was given input it cannot work on."""


class EvalError(GcsError):
    """An evaluation was given input it cannot compare (bad trajectory file, empty run)."""


class SlamError(GcsError):
    """The visual-inertial odometry was given input it cannot use."""


class LinkError(GcsError):
    """A drone link cannot be opened (unknown source, the simulated drone did not start)."""


class RecordingError(GcsError):
    """A recording cannot be written, read or replayed."""
