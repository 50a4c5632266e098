"""wm_core's numpy-only modules for the add-on (never its torch parts).

In the installed extension wm_core travels inside the zip, beside this package; from a source
checkout (tests, tools) it is the top-level ``wm_core`` package of the repo.
"""

try:
    from ..wm_core import config, contract, exporters, formats, geometry, reconstruction  # installed extension
    from ..wm_core.reconstruction import mesh  # noqa: F401  (reconstruction.mesh: the depth-mesh quads)
except ImportError:  # source checkout: worldmirror_blender is a top-level package
    from wm_core import config, contract, exporters, formats, geometry, reconstruction  # noqa: F401
    from wm_core.reconstruction import mesh  # noqa: F401

__all__ = ["config", "contract", "exporters", "formats", "geometry", "reconstruction"]
