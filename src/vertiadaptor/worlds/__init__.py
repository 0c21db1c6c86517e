"""Terrain worlds: the World type, procedural generation, Verti-Bench import."""

from .classes import CLASSES, CLASS_NAMES, NUM_CLASSES, Hardness
from .generate import generate_world
from .verti_bench import import_world
from .world import LEVELS, World, load_worlds

__all__ = ["CLASSES", "CLASS_NAMES", "NUM_CLASSES", "Hardness", "World", "LEVELS", "generate_world",
           "import_world", "load_worlds"]
