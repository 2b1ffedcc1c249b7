"""whydrive: explaining what a self-driving car does and why."""

__version__ = "0.1.0"
