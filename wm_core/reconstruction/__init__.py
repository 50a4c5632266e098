"""The reconstruction layer: images and priors in, a :class:`Reconstruction` in the caller's own
frame out, one module per step (``reconstruct`` in ``pipeline.py`` runs them in order):

1. ``prepare``: views + priors -> the model's input tensors and each view's exact pixel map
   (everything resampled to one processed size; priors relative to the first view);
2. ``run``: device, precision, the one model kept per process, :func:`preflight` (every check
   before a pixel is decoded or a weight loaded), the forward pass;
3. ``frame``: the similarity from the predicted to the prior cameras (poses given), or the depth
   prior's median ratio as scale (only depth), or the first predicted camera as the origin;
4. ``select``: the per-pixel filters, then the voxel merge of the kept Gaussians;
5. ``result``: the :class:`Reconstruction` (numpy), its result folder (``result.npz`` +
   ``result.json``, read back with the layout check or :class:`ResultError`) and every export;
6. ``mesh`` (with ``reconstruct(mesh=MeshOptions(...))``): the screened Poisson surface of the kept
   points, oriented by the predicted normals, density-trimmed, vertex-coloured (``mesh.ply``);
7. ``gaussian_refine`` (with ``reconstruct(refine_gaussians=N)``): the Gaussians optimised against
   the input views by 3DGS's loss and density control, from the output cameras.

Importing the package loads neither torch nor OpenCV (the Blender add-on reads results through
it): only the result's names are here; ``wm_core.reconstruct`` is the front door to the pipeline.
"""

from .result import Reconstruction, ResultError

__all__ = ["Reconstruction", "ResultError"]
