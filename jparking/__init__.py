"""jparking: ParkingE2E in JAX/Flax, with its own simulated parking world."""

__version__ = "0.1.0"
