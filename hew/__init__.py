"""hew: animatable 3D head avatars by deforming a template mesh (HeadEvolver)."""

__version__ = "0.1.0"
