"""Procedural data for tests, training, benchmarks and the demo (pure numpy/scipy, seeded)."""
from .city import CITY_SIZES, City, CityObject, aerial_cameras, generate_city

__all__ = ["CITY_SIZES", "City", "CityObject", "aerial_cameras", "generate_city"]
