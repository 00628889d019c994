"""cablepose: pose estimation for underactuated cable-driven parallel robots."""
__version__ = "0.1.0"
