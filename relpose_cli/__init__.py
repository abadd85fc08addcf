"""relpose: camera rotations for a sparse, unordered set of photos of one object."""

__version__ = "0.1.0"
