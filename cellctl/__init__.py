"""cellctl — a robot cell that learns to grasp compliant food from a human teacher."""

__version__ = "0.1.0"
