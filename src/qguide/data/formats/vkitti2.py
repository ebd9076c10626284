"""Virtual KITTI 2: uint16 centimetre depth, 65535 = sky, split by scene."""

from __future__ import annotations

from pathlib import Path

from qguide.data.datasets import FrameFiles
from qguide.data.formats.dataset_format import (
    Format, Intrinsics, _as_list, _list_files, _make, _pair, _require_dir, _split_map, register_format,
)
from qguide.core.errors import DataError


@register_format
class VKitti2Format(Format):
    """Virtual KITTI 2 (Cabon et al. 2020).

    Layout: ``ROOT/SceneXX/<variation>/frames/rgb/Camera_N/rgb_NNNNN.jpg`` and
    ``ROOT/SceneXX/<variation>/frames/depth/Camera_N/depth_NNNNN.png``: uint16 centimetres
    (metres = value / 100); 65535 (655.35 m) marks sky / far plane and is treated as no return,
    as is 0.

    Options: ``variations`` (default ``clone``), ``cameras`` (default ``Camera_0``), ``scenes``
    (split by scene; default ``train=Scene01,Scene18,Scene20; validation=Scene06; test=Scene02``,
    a mapping or that string). Names: ``SceneXX_<variation>_<camera>_NNNNN``. Intrinsics: the
    ``K[0,0] K[1,1] K[0,2] K[1,2]`` of the first row of ``SceneXX/<variation>/intrinsic.txt`` for
    the camera.
    """

    name = "vkitti2"
    summary = "SceneXX/clone/frames/{rgb,depth}/Camera_0/{rgb_NNNNN.jpg,depth_NNNNN.png}, uint16 cm"
    default_depth_scale = 100.0
    split_presets = ("scene",)
    DEFAULT_SCENES = {"train": ["Scene01", "Scene18", "Scene20"], "validation": ["Scene06"], "test": ["Scene02"]}

    def load(self, root, depth_scale=None, split_preset=None, strict=True, variations=("clone",),
             cameras=("Camera_0",), scenes=None):
        self._preset(split_preset)
        scale = self._scale(depth_scale)
        _require_dir(root, "Virtual KITTI 2")
        smap = _split_map(scenes, "scenes") if scenes is not None else self.DEFAULT_SCENES
        present = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("Scene"))
        if not present:
            raise DataError(f"{root}: no SceneXX folders found (expected ROOT/Scene01/clone/frames/rgb/Camera_0)")
        problems: list[str] = []
        out = {}
        for s, names in smap.items():
            files: list[FrameFiles] = []
            intrs = set()
            for scene in names:
                if scene not in present:
                    continue
                for var in _as_list(variations, "variations"):
                    base = root / scene / var
                    if not base.is_dir():
                        problems.append(f"{base}: variation folder not found")
                        continue
                    for cam in _as_list(cameras, "cameras"):
                        rdir = base / "frames" / "rgb" / cam
                        ddir = base / "frames" / "depth" / cam
                        rgbs = {p.stem.split("_", 1)[-1]: p for p in _list_files(rdir, (".jpg", ".png"))}
                        deps = {p.stem.split("_", 1)[-1]: p for p in _list_files(ddir, (".png",))}
                        if not rgbs and not deps:
                            problems.append(f"{rdir}: no frames found")
                            continue
                        keys = _pair(rgbs, deps, problems, lambda k: rdir / f"rgb_{k}.jpg", lambda k: ddir / f"depth_{k}.png")
                        files += [FrameFiles(f"{scene}_{var}_{cam}_{k}", rgbs[k], deps[k]) for k in keys]
                        intrs.add(_vkitti_intrinsics(base / "intrinsic.txt", cam))
            if files:
                intr = next(iter(intrs)) if len(intrs) == 1 else None
                out[s] = _make(files, scale, (0, 65535), intr, f"{root} [vkitti2 {s}]")
        if not out:
            raise DataError(f"{root}: no frames in scenes {smap} (found {', '.join(present)})")
        return out, problems


def _vkitti_intrinsics(path: Path, cam: str) -> Intrinsics | None:
    if not path.is_file():
        return None
    cam_id = cam.rsplit("_", 1)[-1]
    for line in path.read_text(errors="replace").splitlines()[1:]:
        parts = line.split()
        if len(parts) >= 6 and parts[1] == cam_id:
            try:
                return Intrinsics(*(float(v) for v in parts[2:6]))
            except ValueError:
                raise DataError(f"{path}: malformed intrinsics row {line!r}") from None
    return None
