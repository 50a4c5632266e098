if __package__: from .worldmirror_blender import register, unregister  # noqa: E701,F401  (Blender imports this folder as a package)
