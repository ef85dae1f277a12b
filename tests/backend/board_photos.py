"""Checkerboard photos rendered through known intrinsics: what the camera-from-photos tests
(REST and browser) calibrate from."""

from __future__ import annotations

import cv2
import numpy as np

from workers.labeling.calibration import BoardSpec
from workers.labeling.geometry import Intrinsics, make_transform, rotvec_to_matrix

INTR = Intrinsics(640, 480, 610.0, 612.0, 322.0, 238.0, (0.0, 0.0, 0.0, 0.0, 0.0))
BOARD = BoardSpec(7, 5, 0.025)
TEXEL = 40  # texture px per square
# board poses in the camera (rotation vector, translation m): tilted views, all fully in view
POSES = [
    ([0.15, -0.2, 0.05], [-0.08, -0.05, 0.42]),
    ([-0.25, 0.1, -0.1], [-0.09, -0.06, 0.45]),
    ([0.05, 0.3, 0.2], [-0.11, -0.04, 0.48]),
    ([0.3, 0.05, -0.25], [-0.07, -0.07, 0.40]),
    ([-0.1, -0.3, 0.3], [-0.06, -0.08, 0.50]),
]


def _texture(board: BoardSpec) -> np.ndarray:
    """(rows+3, cols+3) squares of TEXEL px: the (rows+1) x (cols+1) board in a white margin."""
    sq_r, sq_c = board.rows + 1, board.cols + 1
    tex = np.full(((sq_r + 2) * TEXEL, (sq_c + 2) * TEXEL), 255, np.uint8)
    for r in range(sq_r):
        for c in range(sq_c):
            if (r + c) % 2 == 0:
                y, x = (r + 1) * TEXEL, (c + 1) * TEXEL
                tex[y : y + TEXEL, x : x + TEXEL] = 0
    return tex


def render_board(rotvec, t, intr: Intrinsics = INTR, board: BoardSpec = BOARD) -> np.ndarray:
    """(H, W) uint8 photo of the board at pose T_camera_board = (rotvec, t): the first inner
    corner at the board origin, x along a row, as BoardSpec.object_points."""
    T = make_transform(rotvec_to_matrix(rotvec), t)
    # texture px -> board m: the first inner corner is 2 squares in from the texture's corner
    s = board.square_m / TEXEL
    tex_to_board = np.array([[s, 0, -2 * board.square_m], [0, s, -2 * board.square_m], [0, 0, 1]])
    board_to_px = intr.K @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]])
    H = board_to_px @ tex_to_board
    return cv2.warpPerspective(
        _texture(board), H, (intr.width, intr.height), flags=cv2.INTER_AREA,
        borderMode=cv2.BORDER_CONSTANT, borderValue=200,
    )  # fmt: skip


def board_pngs(n: int = len(POSES)) -> list[bytes]:
    """PNG bytes of the first n rendered photos."""
    return [cv2.imencode(".png", render_board(*POSES[k]))[1].tobytes() for k in range(n)]


def blank_png() -> bytes:
    """A grey photo without a board."""
    return cv2.imencode(".png", np.full((INTR.height, INTR.width), 128, np.uint8))[1].tobytes()
