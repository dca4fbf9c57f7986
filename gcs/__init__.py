"""gcs: a ground control station for small indoor drones flown by one camera."""

__version__ = "0.1.0"
