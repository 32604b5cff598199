"""telemu: a real-time emulator of networked teleoperation (Kuzu et al. 2014)."""

__version__ = "0.1.0"
