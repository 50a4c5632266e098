"""Pinhole cases shared by the camera tests (plain and in Blender): (width, height, fx, fy, cx, cy)
for landscape, portrait, fx > fy and fy > fx both ways round, pixels tall enough that AUTO fits
vertically, and an off-centre principal point in both orientations."""

CAMERA_CASES = {
    "landscape": (518, 392, 431.7, 431.7, 259.0, 196.0),
    "portrait": (392, 518, 400.0, 400.0, 196.0, 259.0),
    "fx>fy": (640, 480, 600.0, 450.0, 320.0, 240.0),
    "fy>fx": (640, 480, 450.0, 600.0, 320.0, 240.0),
    "fx>fy tall pixels fit vertically": (400, 300, 500.0, 300.0, 190.0, 160.0),
    "off-centre landscape": (518, 392, 431.7, 431.7, 240.5, 210.25),
    "off-centre portrait": (300, 500, 350.0, 320.0, 170.0, 230.0),
}
