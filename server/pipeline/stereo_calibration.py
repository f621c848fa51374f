"""Stereo calibration from chessboard pairs, rectification, and the calibration file.

calibrate_stereo finds the board's inner corners in every pair (OpenCV's sector-based
detector, with the classic detector and sub-pixel corner refinement as the fallback),
calibrates each camera (intrinsics, distortion), then the pair (rotation R and translation T
of the right camera in the left camera's frame, intrinsics refined jointly), and computes
the rectification (R1, R2, P1, P2, Q; OpenCV's stereoRectify with zero disparity at the
principal points and only valid pixels kept, alpha = 0). Lengths are metres (the square size).

rectify_pair undistorts and rectifies a raw pair with a calibration and returns the
StereoPair the matcher takes: the left rectified camera's intrinsics (from P1) and the
baseline |T_x| of the rectified pair (from P2). A pair whose size is not the calibration's,
or whose rows the calibration does not align (another rig, or a camera knocked since), is an
InvalidInput.

The calibration file (JSON, UTF-8) holds:

    {"format": "foodvol-stereo-calibration", "version": 1,
     "image_size": [width, height],            raw images, pixels
     "board": {"inner_corners": [cols, rows], "square_m": s},
     "pairs_used": n,
     "rms_reprojection_px": {"stereo": r, "left": rl, "right": rr},
     "left":  {"K": 3x3, "dist": [k1, k2, p1, p2, k3]},
     "right": {"K": 3x3, "dist": [...]},
     "R": 3x3, "T_m": [tx, ty, tz],            right camera in the left camera's frame
     "rectification": {"R1": 3x3, "R2": 3x3, "P1": 3x4, "P2": 3x4, "Q": 4x4},
     "rectified": {"fx", "fy", "cx", "cy", "width", "height", "baseline_m"}}

Matrices are nested lists of rows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.camera import Intrinsics
from core.errors import InvalidInput
from server.pipeline.inputs import StereoPair

FORMAT = "foodvol-stereo-calibration"
VERSION = 1
# After rectification the rows of matched features must agree within this (px); more means
# the calibration is not this rig's.
MAX_ROW_ERROR_PX = 2.0


@dataclass(frozen=True)
class StereoCalibration:
    """A calibrated, rectifiable stereo rig. Arrays float64; T_m in metres."""

    image_size: tuple[int, int]  # (width, height) of the raw images
    board: tuple[int, int]
    square_m: float
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T_m: np.ndarray
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    rms_px: float
    rms_left_px: float
    rms_right_px: float
    pairs_used: int

    @property
    def baseline_m(self) -> float:
        """Baseline of the rectified pair: P2[0, 3] = -f B."""
        return float(-self.P2[0, 3] / self.P2[0, 0])

    def rectified_intrinsics(self) -> Intrinsics:
        w, h = self.image_size
        return Intrinsics(
            fx=float(self.P1[0, 0]), fy=float(self.P1[1, 1]), cx=float(self.P1[0, 2]), cy=float(self.P1[1, 2]),
            width=w, height=h,
        )  # fmt: skip

    def to_json(self) -> dict:
        K = self.rectified_intrinsics()
        m = lambda a: np.asarray(a, dtype=float).tolist()  # noqa: E731
        return {
            "format": FORMAT,
            "version": VERSION,
            "image_size": list(self.image_size),
            "board": {"inner_corners": list(self.board), "square_m": self.square_m},
            "pairs_used": self.pairs_used,
            "rms_reprojection_px": {"stereo": self.rms_px, "left": self.rms_left_px, "right": self.rms_right_px},
            "left": {"K": m(self.K1), "dist": m(self.D1.ravel())},
            "right": {"K": m(self.K2), "dist": m(self.D2.ravel())},
            "R": m(self.R),
            "T_m": m(self.T_m.ravel()),
            "rectification": {k: m(getattr(self, k)) for k in ("R1", "R2", "P1", "P2", "Q")},
            "rectified": {
                "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height,
                "baseline_m": self.baseline_m,
            },
        }  # fmt: skip

    @classmethod
    def from_json(cls, doc: dict) -> StereoCalibration:
        """Parse a calibration document; InvalidInput names the first thing wrong."""
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise InvalidInput(f'not a stereo calibration: expected "format": "{FORMAT}"')
        if doc.get("version") != VERSION:
            raise InvalidInput(
                f"stereo calibration version {doc.get('version')!r} is not supported (expected {VERSION})"
            )

        def arr(path: str, shape: tuple[int, ...]) -> np.ndarray:
            node = doc
            for k in path.split("."):
                if not isinstance(node, dict) or k not in node:
                    raise InvalidInput(f"stereo calibration lacks {path!r}")
                node = node[k]
            try:
                a = np.asarray(node, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise InvalidInput(f"stereo calibration {path!r} is not numeric") from exc
            if shape and a.shape != shape:
                raise InvalidInput(f"stereo calibration {path!r} has shape {a.shape}, expected {shape}")
            if not np.all(np.isfinite(a)):
                raise InvalidInput(f"stereo calibration {path!r} has non-finite values")
            return a

        size = arr("image_size", (2,)).astype(int)
        if np.any(size <= 0):
            raise InvalidInput(f"stereo calibration image_size must be positive, got {size.tolist()}")
        rms = doc.get("rms_reprojection_px", {})
        board = doc.get("board", {})
        return cls(
            image_size=(int(size[0]), int(size[1])),
            board=tuple(int(x) for x in board.get("inner_corners", (0, 0))),
            square_m=float(board.get("square_m", 0.0)),
            K1=arr("left.K", (3, 3)),
            D1=arr("left.dist", ()).ravel(),
            K2=arr("right.K", (3, 3)),
            D2=arr("right.dist", ()).ravel(),
            R=arr("R", (3, 3)),
            T_m=arr("T_m", (3,)),
            R1=arr("rectification.R1", (3, 3)),
            R2=arr("rectification.R2", (3, 3)),
            P1=arr("rectification.P1", (3, 4)),
            P2=arr("rectification.P2", (3, 4)),
            Q=arr("rectification.Q", (4, 4)),
            rms_px=float(rms.get("stereo", np.nan)),
            rms_left_px=float(rms.get("left", np.nan)),
            rms_right_px=float(rms.get("right", np.nan)),
            pairs_used=int(doc.get("pairs_used", 0)),
        )


def save_calibration(cal: StereoCalibration, path: str | Path) -> None:
    Path(path).write_text(json.dumps(cal.to_json(), indent=2) + "\n", encoding="utf-8")


def load_calibration(path: str | Path) -> StereoCalibration:
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InvalidInput(f"cannot read stereo calibration {path}: {exc}") from exc
    return StereoCalibration.from_json(doc)


def find_corners(img: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """(cols x rows, 1, 2) float32 inner-corner pixels of a chessboard, or None.

    img : (H, W) uint8 grey or (H, W, 3) BGR; board : inner corners (cols, rows)."""
    grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    ok, c = cv2.findChessboardCornersSB(grey, board, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY)
    if ok:
        return c.astype(np.float32)
    ok, c = cv2.findChessboardCorners(grey, board, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    return cv2.cornerSubPix(grey, c, (11, 11), (-1, -1), crit)


def calibrate_stereo(
    lefts: list[np.ndarray], rights: list[np.ndarray], board: tuple[int, int], square_m: float
) -> tuple[StereoCalibration, list[bool]]:
    """Calibrate a stereo pair from chessboard views.

    lefts, rights : lists of (H, W) uint8 grey (or BGR) images, pair i = (lefts[i], rights[i]);
    board : inner corners (cols, rows); square_m : the squares' side in metres. Returns the
    calibration and, per pair, whether the board was found in both images. InvalidInput when
    the lists differ in length, the images in size, or fewer than 3 pairs show the board."""
    if len(lefts) != len(rights):
        raise InvalidInput(f"{len(lefts)} left but {len(rights)} right images: give one right image per left image")
    if not square_m > 0:
        raise InvalidInput(f"the chessboard's square size must be positive, got {square_m} m")
    if min(board) < 2:
        raise InvalidInput(f"a chessboard needs at least 2x2 inner corners, got {board[0]}x{board[1]}")
    sizes = {a.shape[:2] for a in lefts + rights}
    if len(sizes) != 1:
        raise InvalidInput(f"calibration images differ in size: {sorted(sizes)}; use one camera mode for all")
    h, w = sizes.pop()
    obj = np.zeros((board[0] * board[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0 : board[0], 0 : board[1]].T.reshape(-1, 2) * square_m
    objs, ptl, ptr, found = [], [], [], []
    for a, b in zip(lefts, rights):
        ca, cb = find_corners(a, board), find_corners(b, board)
        ok = ca is not None and cb is not None
        found.append(ok)
        if ok:
            objs.append(obj)
            ptl.append(ca)
            ptr.append(cb)
    if len(objs) < 3:
        raise InvalidInput(
            f"the {board[0]}x{board[1]} chessboard was found in both images of only {len(objs)} of {len(lefts)} pairs "
            "(3 needed): check --board (inner corners, columns x rows) and that the whole board is in view"
        )
    rms_l, K1, D1, _, _ = cv2.calibrateCamera(objs, ptl, (w, h), None, None)
    rms_r, K2, D2, _, _ = cv2.calibrateCamera(objs, ptr, (w, h), None, None)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        objs, ptl, ptr, K1, D1, K2, D2, (w, h), criteria=crit, flags=cv2.CALIB_USE_INTRINSIC_GUESS
    )
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K1, D1, K2, D2, (w, h), R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    cal = StereoCalibration(
        image_size=(w, h),
        board=tuple(board),
        square_m=float(square_m),
        K1=K1,
        D1=D1.ravel(),
        K2=K2,
        D2=D2.ravel(),
        R=R,
        T_m=T.ravel(),
        R1=R1,
        R2=R2,
        P1=P1,
        P2=P2,
        Q=Q,
        rms_px=float(rms),
        rms_left_px=float(rms_l),
        rms_right_px=float(rms_r),
        pairs_used=len(objs),
    )
    return cal, found


def rectify_images(left: np.ndarray, right: np.ndarray, cal: StereoCalibration) -> tuple[np.ndarray, np.ndarray]:
    """Raw (H, W) images -> rectified (H, W) images (bilinear), after checking their size."""
    for name, img in (("left", left), ("right", right)):
        h, w = np.asarray(img).shape[:2]
        if (w, h) != cal.image_size:
            raise InvalidInput(
                f"the {name} image is {w}x{h} but the stereo calibration is for {cal.image_size[0]}x{cal.image_size[1]} "
                "images: use this rig's calibration, at the resolution it was made at",
                code="stereo_calibration_mismatch",
            )
    out = []
    for img, K, D, Rr, P in ((left, cal.K1, cal.D1, cal.R1, cal.P1), (right, cal.K2, cal.D2, cal.R2, cal.P2)):
        mx, my = cv2.initUndistortRectifyMap(K, D, Rr, P, cal.image_size, cv2.CV_32FC1)
        out.append(cv2.remap(np.asarray(img), mx, my, cv2.INTER_LINEAR))
    return out[0], out[1]


def row_misalignment_px(left: np.ndarray, right: np.ndarray, max_features: int = 2000) -> tuple[float, int]:
    """The rows' offset (px) between two images, from SIFT feature matches, and the matches' count.

    A rectified pair has dy = 0 for every true match. Repetitive texture (a chessboard, a dot
    pattern) makes false matches; SIFT's descriptors (with Lowe's ratio test at 0.75) keep far
    fewer of them than binary ORB ones, which on a chessboard pair matched one square up or
    down more often than the true corner. They spread over many offsets, so the offset is the mode of
    the matches' signed dy (0.5 px bins over +-64 px, then the mean of the matches within
    1 px of it) and its absolute value is returned; NaN with fewer than 8 matches."""
    sift = cv2.SIFT_create(max_features)
    g = [a if a.ndim == 2 else cv2.cvtColor(a, cv2.COLOR_BGR2GRAY) for a in (np.asarray(left), np.asarray(right))]
    ka, da = sift.detectAndCompute(g[0], None)
    kb, db = sift.detectAndCompute(g[1], None)
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        return float("nan"), 0
    bf = cv2.BFMatcher(cv2.NORM_L2)
    dys = []
    for pair in bf.knnMatch(da, db, k=2):
        if len(pair) == 2 and pair[0].distance < 0.75 * pair[1].distance:
            pa, pb = ka[pair[0].queryIdx].pt, kb[pair[0].trainIdx].pt
            if pa[0] - pb[0] > -2.0:  # the right image's match lies left of (or at) the left one's
                dys.append(pa[1] - pb[1])
    dy = np.asarray(dys)
    dy = dy[np.abs(dy) < 64]
    if dy.size < 8:
        return float("nan"), int(dy.size)
    hist, edges = np.histogram(dy, bins=256, range=(-64, 64))
    # a 3-bin window smooths the histogram so that an offset between two bins is found
    k = int(np.argmax(np.convolve(hist, np.ones(3), mode="same")))
    mode = 0.5 * (edges[k] + edges[k + 1])
    near = dy[np.abs(dy - mode) <= 1.0]
    return float(abs(near.mean())), int(dy.size)


def rectify_pair(left: np.ndarray, right: np.ndarray, calibration: StereoCalibration) -> StereoPair:
    """Raw pair -> rectified StereoPair (left rectified intrinsics, rectified baseline, grey).

    left, right : (H, W) uint8 grey or (H, W, 3) images of calibration.image_size. Raises
    InvalidInput when the size differs or when, after rectification, matched features still
    differ in row by more than MAX_ROW_ERROR_PX (the calibration is not this rig's)."""
    L, R = rectify_images(left, right, calibration)
    dy, n = row_misalignment_px(L, R)
    if n >= 8 and dy > MAX_ROW_ERROR_PX:
        raise InvalidInput(
            f"after rectification with this calibration the pair's rows still differ by {dy:.1f} px (median of {n} "
            "matched features): the calibration does not match these images; recalibrate the rig",
            code="stereo_calibration_mismatch",
        )
    grey = [a if a.ndim == 2 else cv2.cvtColor(a, cv2.COLOR_BGR2GRAY) for a in (L, R)]
    return StereoPair(
        left=grey[0], right=grey[1], intrinsics=calibration.rectified_intrinsics(), baseline_m=calibration.baseline_m
    )
