"""MoCapDeform: monocular 3D human motion capture in deformable scenes."""
__version__ = "0.1.0"
