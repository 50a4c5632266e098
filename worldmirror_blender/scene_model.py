"""A reconstruction in the scene: its root, its parts found by their role (``contract.ROLE`` on
every object the importer builds, see build/scene.py), what its root records, removing it and
replacing it."""

import json

import bpy

from .build.scene import RECONSTRUCTION_ID, ROOT_TAG, all_or_nothing
from .core import contract

CAMERA_ROLES = ("view_camera", "shot_camera")


def root_of(obj):
    """The root empty of the reconstruction ``obj`` belongs to (``obj`` itself or a parent), or None."""
    while obj is not None:
        if obj.get(contract.ROLE) == "root":
            return obj
        obj = obj.parent
    return None


def children_with_role(root, *roles) -> list:
    """The objects under ``root`` with one of ``roles``."""
    return [o for o in root.children_recursive if o.get(contract.ROLE) in roles]


def view_cameras(root) -> list:
    """The view cameras under ``root`` in view order."""
    return sorted(children_with_role(root, "view_camera"), key=lambda o: o["wm_view_index"])


def metadata(root) -> dict:
    """The result's metadata the root records (``ROOT_TAG``), {} when there is none readable."""
    try:
        info = json.loads(root.get(ROOT_TAG, "{}"))
    except (TypeError, ValueError):
        return {}
    return info if isinstance(info, dict) else {}


def solve_summary(root, worst: int = 3) -> list[str]:
    """Lines on the camera solve of the reconstruction under ``root``: its error over the frames it
    solved and its lens, then its ``worst`` frames (names and RMS), or why it failed; [] without one."""
    info = metadata(root)
    solve, names = info.get("solve"), info.get("names") or []
    if not isinstance(solve, dict):
        return []
    if "error" in solve:
        return [f"camera solve failed: {solve['error']}", "the cameras are the model's"]
    lens = solve["lens"]
    focal = f"f {lens['f']:.1f} px" if "f" in lens else f"fx {lens['fx']:.1f} fy {lens['fy']:.1f} px"
    lines = [f"solve {solve['rms_px']:.2f} px RMS, {solve['frames_solved']}/{len(solve['frame_rms_px'])} frames",
             f"{lens['model']} {focal}"]
    rms = solve["frame_rms_px"]
    frames = [f"{names[i] if i < len(names) else i} " + ("unsolved" if rms[i] is None else f"{rms[i]:.2f} px")
              for i in solve["worst_frames"][:worst]]
    if frames:
        lines.append("worst: " + ", ".join(frames))
    return lines


def refinement_summary(root) -> str | None:
    """One line on the Gaussian refinement of the reconstruction under ``root`` (iterations asked
    for, mean training-view PSNR before and after, where it stopped early); None without one."""
    report = metadata(root).get("gaussian_refinement")
    if not isinstance(report, dict):
        return None
    asked, done = report["iterations"], report["iterations_done"]
    line = f"Gaussians refined: {asked} iterations, PSNR {report['psnr_before']:.1f} -> {report['psnr_after']:.1f} dB"
    return line + (f" (stopped after {done})" if done < asked else "")


def first_with_role(root, role, what: str):
    """The first object under ``root`` with ``role``; ValueError naming ``what`` it lacks."""
    found = children_with_role(root, role)
    if not found:
        raise ValueError(f"{root.name} has no {what}")
    return found[0]


def parts(root) -> tuple[list, list]:
    """(objects, collections) made for the reconstruction of ``root`` (tagged with its id by the
    importer), wherever the user moved or renamed them."""
    key = root[RECONSTRUCTION_ID]
    return ([o for o in bpy.data.objects if o.get(RECONSTRUCTION_ID) == key],
            [c for c in bpy.data.collections if c.get(RECONSTRUCTION_ID) == key])


def remove(root, scene) -> None:
    """Delete a reconstruction's objects, collections and their now unused data (no orphans left).
    Objects the user put into its collections, and linked nowhere else, move to ``scene``'s collection."""
    objects, collections = parts(root)
    for obj in {o for c in collections for o in c.objects if o not in objects}:  # the user's, put there
        if set(obj.users_collection) <= set(collections):
            scene.collection.objects.link(obj)
    for child in {c for parent in collections for c in parent.children if c not in collections}:
        if not _linked_outside(child, collections):
            scene.collection.children.link(child)
    pools = {bpy.types.Mesh: bpy.data.meshes, bpy.types.Camera: bpy.data.cameras,
             bpy.types.PointCloud: bpy.data.pointclouds}
    for obj in objects:
        data = obj.data
        # Object and data (e.g. an animated lens) each hold an action before slotted actions (4.4+).
        actions = {a for a in (_action(obj), _action(data)) if a is not None}
        bpy.data.objects.remove(obj)
        if data is not None and data.users == 0 and type(data) in pools:
            pools[type(data)].remove(data)
        for action in actions:
            if action.users == 0:
                bpy.data.actions.remove(action)
    for collection in collections:
        bpy.data.collections.remove(collection)


def replace(old_root, scene, build):
    """The root ``build()`` returns, once ``old_root``'s reconstruction is removed; all or nothing:
    if the removal fails the new one is removed and the old one stays as it was."""
    replaced = old_root.name
    with all_or_nothing():
        root = build()
        try:
            remove(old_root, scene)
        except Exception as e:
            raise RuntimeError(f"could not replace {replaced} ({type(e).__name__}: {e}); it stays as it "
                               "was and the new reconstruction is not added") from e
    return root


def _linked_outside(collection, collections) -> bool:
    """Whether ``collection`` is a child of a collection or scene other than ``collections``."""
    return (any(collection.name in c.children for c in bpy.data.collections if c not in collections)
            or any(collection.name in s.collection.children for s in bpy.data.scenes))


def _action(block):
    animation = getattr(block, "animation_data", None)
    return animation.action if animation is not None else None
