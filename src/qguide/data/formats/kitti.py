"""KITTI depth completion: semi-dense LiDAR ground truth with the RGB of KITTI raw."""

from __future__ import annotations

from pathlib import Path

from qguide.data.datasets import SPLITS, FrameFiles
from qguide.data.formats.dataset_format import (
    Format, Intrinsics, _as_list, _list_files, _make, _pair, _require_dir, register_format,
)
from qguide.core.errors import ConfigError, DataError


@register_format
class KittiFormat(Format):
    """KITTI depth completion ground truth with RGB from KITTI raw (Uhrig et al. 3DV 2017).

    GT: ``ROOT/data_depth_annotated/{train,val}/<drive>/proj_depth/groundtruth/<camera>/<frame>.png``
    (``ROOT`` may also be the ``data_depth_annotated`` folder itself): uint16, metres x 256,
    0 = no ground truth. RGB: ``<raw_root>/<date>/<drive>/<camera>/data/<frame>.png`` with
    ``date = drive[:10]``; ``raw_root`` defaults to ``ROOT/raw`` if it exists, else ``ROOT``.

    **The GT is semi-dense** (``SEMI_DENSE = True``, and every dataset has ``semi_dense``): only
    about 15-20 % of pixels (accumulated LiDAR, none in the top rows) have ground truth, so
    sampling patterns may only sample pixels that have GT, and metrics are computed on GT
    pixels only.

    Options: ``cameras`` (``image_02`` default, ``image_03``, or both), ``raw_root``.
    Splits: KITTI ``train`` -> ``train``; KITTI ``val`` -> ``validation`` / ``test`` **by drive**:
    the val drives are sorted by name and alternate, even positions (0, 2, ...) to validation and
    odd positions to test; with a single val drive its frames are halved in time (first half
    validation). Intrinsics: ``P_rect_02`` / ``P_rect_03`` of ``<raw_root>/<date>/calib_cam_to_cam.txt``
    when every drive of the split shares them, else ``None``.
    """

    name = "kitti"
    summary = "data_depth_annotated/{train,val}/<drive>/proj_depth/groundtruth/image_02 + KITTI raw RGB"
    SEMI_DENSE = True
    default_depth_scale = 256.0
    split_presets = ("alternate",)

    def load(self, root, depth_scale=None, split_preset=None, strict=True, cameras=("image_02",), raw_root=None):
        self._preset(split_preset)
        scale = self._scale(depth_scale)
        cams = _as_list(cameras, "cameras")
        for c in cams:
            if c not in ("image_02", "image_03"):
                raise ConfigError(f"format kitti: camera {c!r} is not image_02 or image_03")
        ann = root / "data_depth_annotated" if (root / "data_depth_annotated").is_dir() else root
        if not (ann / "train").is_dir() and not (ann / "val").is_dir():
            raise DataError(f"{ann}: neither train/ nor val/ found (expected data_depth_annotated/{{train,val}}/<drive>)")
        raw = Path(raw_root) if raw_root else (root / "raw" if (root / "raw").is_dir() else root)
        _require_dir(raw, "KITTI raw (option raw_root)")
        problems: list[str] = []
        calib_cache: dict[tuple[str, str], Intrinsics | None] = {}

        def drive_files(kind: str, drive: Path) -> tuple[list[FrameFiles], set]:
            files: list[FrameFiles] = []
            intrs = set()
            date = drive.name[:10]
            for cam in cams:
                gdir = drive / "proj_depth" / "groundtruth" / cam
                rdir = raw / date / drive.name / cam / "data"
                gts = {p.stem: p for p in _list_files(gdir, (".png",))}
                if not gts:
                    problems.append(f"{gdir}: no ground-truth PNGs found")
                    continue
                rgbs = {k: rdir / f"{k}.png" for k in gts if (rdir / f"{k}.png").is_file()}
                if not rdir.is_dir():
                    problems.append(f"{rdir}: KITTI raw RGB folder not found for {len(gts)} GT frames of {drive.name}")
                    continue
                keys = _pair(rgbs, gts, problems, rgb_hint=lambda k: rdir / f"{k}.png")
                files += [FrameFiles(f"{drive.name}_{cam}_{k}", rgbs[k], gts[k]) for k in keys]
                key = (date, cam)
                if key not in calib_cache:
                    calib_cache[key] = _kitti_calib(raw / date / "calib_cam_to_cam.txt", cam)
                intrs.add(calib_cache[key])
            return files, intrs

        split_files: dict[str, list[FrameFiles]] = {s: [] for s in SPLITS}
        split_intr: dict[str, set] = {s: set() for s in SPLITS}
        train_drives = sorted(p for p in (ann / "train").iterdir() if p.is_dir()) if (ann / "train").is_dir() else []
        val_drives = sorted(p for p in (ann / "val").iterdir() if p.is_dir()) if (ann / "val").is_dir() else []
        for d in train_drives:
            f, i = drive_files("train", d)
            split_files["train"] += f
            split_intr["train"] |= i
        if len(val_drives) == 1:
            f, i = drive_files("val", val_drives[0])
            half = (len(f) + 1) // 2
            split_files["validation"] += f[:half]
            split_files["test"] += f[half:]
            split_intr["validation"] |= i
            split_intr["test"] |= i
        else:
            for n, d in enumerate(val_drives):
                s = "validation" if n % 2 == 0 else "test"
                f, i = drive_files("val", d)
                split_files[s] += f
                split_intr[s] |= i
        out = {}
        for s, files in split_files.items():
            if files:
                intr = next(iter(split_intr[s])) if len(split_intr[s]) == 1 else None
                out[s] = _make(files, scale, (0,), intr, f"{root} [kitti {s}]", semi_dense=True)
        return out, problems


def _kitti_calib(path: Path, cam: str) -> Intrinsics | None:
    if not path.is_file():
        return None
    key = "P_rect_" + cam[-2:] + ":"
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith(key):
            try:
                v = [float(x) for x in line[len(key) :].split()]
                return Intrinsics(v[0], v[5], v[2], v[6])
            except (ValueError, IndexError):
                raise DataError(f"{path}: malformed {key[:-1]} line") from None
    return None
