from .worldmirror_blender import register, unregister  # noqa: F401
