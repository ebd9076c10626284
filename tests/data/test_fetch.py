"""qguide data fetch: the registry, resumable verified downloads, safe atomic unpacking.

Every download here comes from a loopback HTTP server (127.0.0.1, port 0) serving fixture archives
built in the test, with HTTP Range support; no test touches the internet.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import shlex
import tarfile
import threading
import time
import zipfile
from dataclasses import replace
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest
from PIL import Image

from qguide.cli import main
from qguide.data.fetch import (
    ENV_BASE_URL,
    FETCHABLE,
    MARKER,
    ArchiveError,
    ChecksumError,
    FetchEntry,
    Resource,
    fetch,
    fetch_hint,
    format_list,
    get_entry,
    resolve_urls,
    safe_extract,
)
from qguide.data.formats import FORMATS, open_dataset
from qguide.core.errors import ConfigError, DataError

W, H = 16, 12
N = 8  # frames per sequence


# ----------------------------------------------------------------------------- loopback server


class _State:
    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}
        self.requests: list[tuple[str, str | None]] = []
        self.cut: set[str] = set()  # next GET of these names sends half the body, then closes
        self.no_range: set[str] = set()  # these names ignore Range (200 with the whole body)


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, *args) -> None:  # quiet
        pass

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        st: _State = self.server.state  # type: ignore[attr-defined]
        name = urlparse(self.path).path.rsplit("/", 1)[-1]
        rng = self.headers.get("Range")
        st.requests.append((name, rng))
        data = st.files.get(name)
        if data is None:
            self.send_error(404, "no such file")
            return
        start = 0
        if rng and name not in st.no_range:
            start = int(re.match(r"bytes=(\d+)-$", rng).group(1))
            if start >= len(data):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        body = data[start:]
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Accept-Ranges", "bytes")
        self.end_headers()
        if name in st.cut:
            st.cut.discard(name)
            self.wfile.write(body[: len(body) // 2])
            self.wfile.flush()
            self.close_connection = True
            return
        self.wfile.write(body)


@pytest.fixture
def server():
    """A loopback server that stops by itself after 120 s at the latest."""
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.daemon_threads = True
    srv.timeout = 0.1
    srv.state = _State()  # type: ignore[attr-defined]
    stop = threading.Event()

    def loop() -> None:
        deadline = time.monotonic() + 120
        while not stop.is_set() and time.monotonic() < deadline:
            srv.handle_request()

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    srv.base = f"http://127.0.0.1:{srv.server_address[1]}/files"  # type: ignore[attr-defined]
    try:
        yield srv
    finally:
        stop.set()
        t.join(timeout=10)
        srv.server_close()


# ----------------------------------------------------------------------------- fixture archives


def _png(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def _rgb(i: int) -> np.ndarray:
    return np.random.default_rng(i).integers(0, 256, (H, W, 3), dtype=np.uint8)


def _codes(i: int, lo: int, span: int) -> np.ndarray:
    d = (lo + span * np.arange(H * W).reshape(H, W) / (H * W) + i).astype(np.uint16)
    d[0, 0] = 0
    return d


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _tgz(members: dict[str, bytes], links: dict[str, str] | None = None, hard: dict[str, str] | None = None) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        dirs = sorted({str(Path(n).parent) for n in members} - {"."})
        for d in dirs:
            ti = tarfile.TarInfo(d)
            ti.type = tarfile.DIRTYPE
            ti.mode = 0o755
            tf.addfile(ti)
        for name, data in members.items():
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
        for name, target in (links or {}).items():
            ti = tarfile.TarInfo(name)
            ti.type = tarfile.SYMTYPE
            ti.linkname = target
            tf.addfile(ti)
        for name, target in (hard or {}).items():
            ti = tarfile.TarInfo(name)
            ti.type = tarfile.LNKTYPE
            ti.linkname = target
            tf.addfile(ti)
    return buf.getvalue()


def seven_scenes_zip(scene: str) -> bytes:
    """Like Microsoft's: SCENE/seq-0K.zip (each holding seq-0K/frame-*.color.png/.depth.png/.pose.txt)."""
    outer = {f"{scene}/TrainSplit.txt": b"sequence1\n", f"{scene}/TestSplit.txt": b"sequence2\n"}
    for seq in ("seq-01", "seq-02"):
        inner = {}
        for i in range(N):
            inner[f"{seq}/frame-{i:06d}.color.png"] = _png(_rgb(i))
            inner[f"{seq}/frame-{i:06d}.depth.png"] = _png(_codes(i, 800, 2000))  # mm
            inner[f"{seq}/frame-{i:06d}.pose.txt"] = b"1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
        outer[f"{scene}/{seq}.zip"] = _zip(inner)
    return _zip(outer)


def tum_tgz(stem: str) -> bytes:
    """Like TUM's: rgbd_dataset_freiburgX_Y/{rgb,depth}.txt, rgb/*.png, depth/*.png (x 5000)."""
    m: dict[str, bytes] = {}
    rgb_lines, depth_lines = ["# color images", "# file: 'x.bag'", "# timestamp filename"], ["# depth maps"]
    for i in range(N):
        tr, td = 1305031102.0 + i / 30, 1305031102.0 + i / 30 + 0.004
        rgb_lines.append(f"{tr:.6f} rgb/{tr:.6f}.png")
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
        m[f"{stem}/rgb/{tr:.6f}.png"] = _png(_rgb(i))
        m[f"{stem}/depth/{td:.6f}.png"] = _png(_codes(i, 5000, 10000))  # 1-3 m
    m[f"{stem}/rgb.txt"] = ("\n".join(rgb_lines) + "\n").encode()
    m[f"{stem}/depth.txt"] = ("\n".join(depth_lines) + "\n").encode()
    m[f"{stem}/groundtruth.txt"] = b"# ground truth trajectory\n"
    return _tgz(m)


def nyu_files(tmp: Path) -> dict[str, bytes]:
    h5py = pytest.importorskip("h5py")
    import scipy.io

    p = tmp / "labeled.mat"
    with h5py.File(p, "w") as f:  # MATLAB v7.3 as HDF5 sees it: (N, 3, W, H) and (N, W, H)
        f["images"] = np.stack([_rgb(i).transpose(2, 1, 0) for i in range(N)])
        f["depths"] = np.stack([(_codes(i, 1000, 3000) / 1000).astype(np.float32).T for i in range(N)])
    s = tmp / "splits.mat"
    scipy.io.savemat(s, {"trainNdxs": np.arange(1, 7).reshape(-1, 1), "testNdxs": np.array([[7], [8]])})
    return {"nyu_depth_v2_labeled.mat": p.read_bytes(), "splits.mat": s.read_bytes()}


def kitti_selection_zip() -> bytes:
    m = {}
    for drive in ("2011_09_26_drive_0002_sync", "2011_09_26_drive_0005_sync"):
        for k in range(N // 2):
            f = f"{5 + k:010d}_image_02"
            base = "depth_selection/val_selection_cropped"
            m[f"{base}/image/{drive}_image_{f}.png"] = _png(_rgb(k))
            m[f"{base}/groundtruth_depth/{drive}_groundtruth_depth_{f}.png"] = _png(_codes(k, 256, 2560))
            m[f"{base}/velodyne_raw/{drive}_velodyne_raw_{f}.png"] = _png(_codes(k, 256, 2560))
            m[f"{base}/intrinsics/{drive}_image_{f}.txt"] = b"721.5 0 609.6 0 721.5 172.9 0 0 1\n"
    m["depth_selection/test_depth_completion_anonymous/image/0000000000.png"] = _png(_rgb(0))
    return _zip(m)


def fixture_files(entry: FetchEntry, tmp: Path) -> tuple[dict[str, bytes], int]:
    """Files imitating ``entry``'s downloads, and the number of frames its loader should find."""
    if entry.format == "7scenes":
        (res,) = entry.files
        return {res.filename: seven_scenes_zip(res.strip)}, 2 * N
    if entry.format == "tum":
        (res,) = entry.files
        return {res.filename: tum_tgz(res.filename[: -len(".tgz")])}, N
    if entry.format == "nyuv2":
        return nyu_files(tmp), N
    if entry.name == "kitti-depth-selection":
        return {"data_depth_selection.zip": kitti_selection_zip()}, N
    raise AssertionError(f"no fixture for {entry.name}: add one when adding a dataset to FETCHABLE")


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _leftovers(parent: Path, keep: str = "") -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name != keep)


# ----------------------------------------------------------------------------- the registry


def test_registry_entries_are_consistent():
    assert {"7scenes-redkitchen", "tum-fr1-desk", "nyuv2-labeled", "kitti-depth-selection"} <= set(FETCHABLE)
    for name, e in FETCHABLE.items():
        assert e.name == name and e.format in FORMATS, name
        accepted = FORMATS[e.format].option_names()
        assert set(e.options) <= set(accepted), name
        assert e.licence and e.licence_url.startswith("https://") and e.homepage.startswith("https://")
        for r in e.files:
            assert r.url.startswith(("https://", "http://")) and r.url.endswith("/" + r.filename), name
    assert all(r.sha256 and r.size for n, e in FETCHABLE.items() if n.startswith("tum-") for r in e.files)
    assert FETCHABLE["7scenes-redkitchen"].files[0].url == (
        "https://download.microsoft.com/download/2/8/5/28564B23-0828-408F-8631-23B1EFF1DAC8/redkitchen.zip")
    assert FETCHABLE["tum-fr1-desk"].files[0].url == (
        "https://cvg.cit.tum.de/rgbd/dataset/freiburg1/rgbd_dataset_freiburg1_desk.tgz")
    with pytest.raises(ConfigError, match="did you mean 7scenes-redkitchen"):
        get_entry("7scenes-redkitchn")


def test_list_prints_names_then_a_blank_line_then_descriptions(capsys):
    assert main(["data", "fetch", "--list"]) == 0
    out = capsys.readouterr().out
    names, rest = out.split("\n\n", 1)
    assert names.splitlines() == list(FETCHABLE)
    descs = rest.strip().splitlines()
    assert [d.split(":", 1)[0] for d in descs] == list(FETCHABLE)
    assert out.strip() == format_list().strip()


def test_fetch_hint_names_the_command_in_the_missing_root_error(tmp_path):
    assert fetch_hint("7scenes", "../shared/data/7scenes-redkitchen") == (
        "fetch it with: qguide data fetch 7scenes-redkitchen --to ../shared/data/7scenes-redkitchen")
    assert fetch_hint("tum", "/d/x").startswith("fetch one with: qguide data fetch tum-fr1-xyz --to /d/x")
    assert fetch_hint("synthia") == "" and fetch_hint("folder") == ""
    with pytest.raises(DataError, match=r"7scenes-redkitchen: not found; fetch it with: qguide data fetch "
                                        r"7scenes-redkitchen --to .*7scenes-redkitchen$"):
        open_dataset("7scenes", tmp_path / "7scenes-redkitchen")


def test_url_overrides(monkeypatch):
    e = FETCHABLE["nyuv2-labeled"]
    monkeypatch.delenv(ENV_BASE_URL, raising=False)
    assert resolve_urls(e) == [r.url for r in e.files]
    assert resolve_urls(e, mirror="http://m/x/") == ["http://m/x/splits.mat", "http://m/x/nyu_depth_v2_labeled.mat"]
    monkeypatch.setenv(ENV_BASE_URL, "http://env")
    assert resolve_urls(e)[0] == "http://env/splits.mat"
    assert resolve_urls(e, mirror="http://m")[0] == "http://m/splits.mat"  # the option wins
    assert resolve_urls(FETCHABLE["tum-fr1-desk"], url="http://one/f.tgz") == ["http://one/f.tgz"]
    with pytest.raises(ConfigError, match="has 2 files"):
        resolve_urls(e, url="http://one/f.mat")


# ----------------------------------------------------------------------------- every dataset


@pytest.mark.parametrize("name", sorted(FETCHABLE))
def test_fetch_verify_unpack_and_load_every_dataset(name, server, tmp_path):
    entry = FETCHABLE[name]
    (tmp_path / "build").mkdir()
    files, n_frames = fixture_files(entry, tmp_path / "build")
    server.state.files.update(files)
    parent = tmp_path / "datasets"
    lines: list[str] = []
    res = fetch(name, parent / name, mirror=server.base, sha256={k: _sha(v) for k, v in files.items()},
                progress=False, retries=0, echo=lines.append)
    assert all(res.verified.values()) and res.sha256 == {k: _sha(v) for k, v in files.items()}
    assert _leftovers(parent) == [name]  # no staging folder, no temporary unpack folder
    splits = open_dataset(entry.format, res.loader_root, **entry.options)
    assert sum(len(d) for d in splits.values()) == n_frames
    frame = splits["train"][0]
    assert frame.rgb.shape == (H, W, 3) and frame.depth.shape == (H, W)
    valid = frame.depth[frame.depth > 0]
    assert valid.size == H * W - 1 and 0.5 < valid.min() and valid.max() < 12  # decoded to metres
    marker = json.loads((parent / name / MARKER).read_text())
    assert marker["name"] == name and marker["format"] == entry.format
    assert {f["filename"]: f["sha256"] for f in marker["files"]} == res.sha256
    # the licence is shown before the download and again after
    first_dl = next(i for i, ln in enumerate(lines) if ln.startswith("downloading"))
    assert any(entry.licence in ln for ln in lines[:first_dl]) and entry.licence in lines[-1]
    if entry.format == "7scenes":  # nested sequence archives unpacked in place
        assert (parent / name / "seq-01").is_dir() and not list((parent / name).glob("*.zip"))
        assert splits["train"].intrinsics == (585.0, 585.0, 320.0, 240.0)
    if entry.format == "tum":  # the sequence folder keeps its name: freiburg intrinsics by name
        fr = re.search(r"freiburg(\d)", entry.files[0].filename).group(1)
        assert splits["train"].intrinsics == FORMATS["tum"].INTRINSICS[f"freiburg{fr}"]
    if entry.name == "kitti-depth-selection":
        assert splits["train"].semi_dense
        assert splits["train"].names[0] == "2011_09_26_drive_0002_0000000005_image_02"
    # fetching again is a no-op
    assert fetch(name, parent / name, mirror=server.base, progress=False, echo=lines.append).already
    n_requests = len(server.state.requests)
    assert n_requests == len(files)


def test_cli_fetch_with_env_mirror_then_check(server, tmp_path, monkeypatch, capsys):
    files = {"data_depth_selection.zip": kitti_selection_zip()}
    server.state.files.update(files)
    monkeypatch.setenv(ENV_BASE_URL, server.base)
    dest = tmp_path / "kitti"
    assert main(["data", "fetch", "kitti-depth-selection", "--to", str(dest), "-q", "--retries", "0"]) == 0
    out = capsys.readouterr().out
    digest = _sha(files["data_depth_selection.zip"])
    assert f"sha256 data_depth_selection.zip: {digest} (no published checksum" in out  # printed where unknown
    assert json.loads((dest / MARKER).read_text())["files"][0] == {
        "filename": "data_depth_selection.zip", "url": f"{server.base}/data_depth_selection.zip",
        "sha256": digest, "verified": False}
    check_cmd = shlex.split(next(ln for ln in out.splitlines() if "check it:" in ln).split("check it:", 1)[1])
    assert check_cmd[:3] == ["qguide", "data", "check"]
    assert main(["data", "check", *check_cmd[3:]]) == 0  # the printed command works as printed
    assert "OK: no problems found" in capsys.readouterr().out


# ----------------------------------------------------------------------------- resuming


def test_interrupted_download_resumes_with_range(server, tmp_path):
    data = tum_tgz("rgbd_dataset_freiburg1_desk")
    name = "rgbd_dataset_freiburg1_desk.tgz"
    server.state.files[name] = data
    server.state.cut.add(name)
    dest = tmp_path / "tum"
    kw = dict(mirror=server.base, sha256=_sha(data), progress=False, echo=lambda s: None, timeout=10)
    with pytest.raises(DataError, match=r"download interrupted .*run the same command again to resume"):
        fetch("tum-fr1-desk", dest, retries=0, **kw)
    part = tmp_path / ".tum.fetch" / f"{name}.part"
    assert part.stat().st_size == len(data) // 2 and not dest.exists()
    res = fetch("tum-fr1-desk", dest, retries=0, **kw)
    assert server.state.requests[-1] == (name, f"bytes={len(data) // 2}-")  # continued, not restarted
    assert res.verified[name] and _leftovers(tmp_path) == ["tum"]
    assert sum(len(d) for d in open_dataset("tum", dest).values()) == N
    # bytes of another URL are not continued: a .part from another mirror starts again
    server.state.cut.add(name)
    with pytest.raises(DataError, match="interrupted"):
        fetch("tum-fr1-desk", tmp_path / "t2", retries=0, **kw)
    kw["mirror"] = server.base.replace("/files", "/other")
    fetch("tum-fr1-desk", tmp_path / "t2", retries=0, **kw)
    assert server.state.requests[-1] == (name, None)


def test_retries_resume_within_one_call_and_servers_without_range_restart(server, tmp_path):
    data = kitti_selection_zip()
    name = "data_depth_selection.zip"
    server.state.files[name] = data
    server.state.cut.add(name)
    kw = dict(mirror=server.base, sha256=_sha(data), progress=False, echo=lambda s: None, timeout=10, retry_wait=0)
    fetch("kitti-depth-selection", tmp_path / "a", retries=1, **kw)
    assert [r for _, r in server.state.requests] == [None, f"bytes={len(data) // 2}-"]
    # a server that ignores Range answers 200 with the whole file: it is read again from the start
    server.state.no_range.add(name)
    server.state.cut.add(name)
    res = fetch("kitti-depth-selection", tmp_path / "b", retries=1, **kw)
    assert res.verified[name] and (tmp_path / "b" / "val_selection_cropped" / "image").is_dir()


# ----------------------------------------------------------------------------- corrupt downloads


def test_corrupt_download_is_detected_and_nothing_is_left(server, tmp_path, capsys):
    good = tum_tgz("rgbd_dataset_freiburg1_desk")
    bad = bytearray(good)
    bad[len(bad) // 2] ^= 0xFF
    name = "rgbd_dataset_freiburg1_desk.tgz"
    server.state.files[name] = bytes(bad)
    dest = tmp_path / "tum"
    with pytest.raises(ChecksumError, match=f"{name}: SHA-256 mismatch \\(expected {_sha(good)}, got {_sha(bad)}\\)"):
        fetch("tum-fr1-desk", dest, mirror=server.base, sha256=_sha(good), progress=False, echo=lambda s: None,
              retries=0)
    assert _leftovers(tmp_path) == []
    # on the CLI: one line, exit status 2, nothing left
    rc = main(["data", "fetch", "tum-fr1-desk", "--to", str(dest), "--mirror", server.base, "--sha256", _sha(good),
               "-q", "--retries", "0"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "SHA-256 mismatch" in err and "deleted" in err
    assert _leftovers(tmp_path) == []


def test_pinned_registry_checksum_and_size_are_enforced(server, tmp_path):
    """The TUM entries pin size and SHA-256: a file of another size is refused before downloading it."""
    name = "rgbd_dataset_freiburg1_desk.tgz"
    server.state.files[name] = tum_tgz("rgbd_dataset_freiburg1_desk")
    with pytest.raises(DataError, match=r"offers \d+ bytes but rgbd_dataset_freiburg1_desk\.tgz has 344011403"):
        fetch("tum-fr1-desk", tmp_path / "t", mirror=server.base, progress=False, echo=lambda s: None, retries=0)
    assert _leftovers(tmp_path) == []
    entry = replace(FETCHABLE["tum-fr1-desk"],
                    files=(replace(FETCHABLE["tum-fr1-desk"].files[0], size=None),))  # the hash alone
    with pytest.raises(ChecksumError, match="expected e983d683"):
        fetch(entry, tmp_path / "t", mirror=server.base, progress=False, echo=lambda s: None, retries=0)
    assert _leftovers(tmp_path) == []


def test_http_errors_and_corrupt_archives_leave_nothing(server, tmp_path):
    with pytest.raises(DataError, match="download failed .*Connection refused"):  # nothing listens on port 1
        fetch("kitti-depth-selection", tmp_path / "k", mirror="http://127.0.0.1:1", progress=False,
              echo=lambda s: None, retries=0, timeout=5)
    assert _leftovers(tmp_path) == []
    with pytest.raises(DataError, match="HTTP error 404"):
        fetch("kitti-depth-selection", tmp_path / "k", mirror=server.base, progress=False, echo=lambda s: None,
              retries=0)
    assert _leftovers(tmp_path) == []
    junk = b"this is not a zip file" * 10
    server.state.files["data_depth_selection.zip"] = junk
    with pytest.raises(ArchiveError, match="not a readable zip archive"):
        fetch("kitti-depth-selection", tmp_path / "k", mirror=server.base, sha256=_sha(junk), progress=False,
              echo=lambda s: None, retries=0)
    assert _leftovers(tmp_path) == []


# ----------------------------------------------------------------------------- unsafe archives


def _entry(filename: str, kind: str, url: str, strip: str | None = None) -> FetchEntry:
    return FetchEntry("test-archive", "a test archive", (Resource(url, filename, None, None, kind, strip=strip),),
                      "folder", "test licence", "https://example.org/licence", "https://example.org")


_UNSAFE = {
    "zip-dotdot": ("bad.zip", "zip", lambda: _zip({"ok/a.txt": b"a", "../evil.txt": b"x"}), "'..'"),
    "zip-absolute": ("bad.zip", "zip", lambda: _zip({"/tmp/evil.txt": b"x"}), "absolute"),
    "tar-dotdot": ("bad.tgz", "tgz", lambda: _tgz({"ok/a.txt": b"a", "ok/../../evil.txt": b"x"}), "'..'"),
    "tar-symlink-out": ("bad.tgz", "tgz", lambda: _tgz({"ok/a.txt": b"a"}, links={"ok/link": "../../evil"}),
                        "outside the folder"),
    "tar-symlink-abs": ("bad.tgz", "tgz", lambda: _tgz({"ok/a.txt": b"a"}, links={"ok/etc": "/etc"}),
                        "absolute path"),
    # each link looks inside on paper, but "b" -> "." makes the ".." of "a" climb one level more
    "tar-symlink-chain": ("bad.tgz", "tgz", lambda: _tgz({"ok/a.txt": b"a"}, links={"ok/b": ".",
                                                                                   "ok/c": "b/x/../../.."}),
                          "leads outside the folder"),
    "tar-hardlink-out": ("bad.tgz", "tgz", lambda: _tgz({"ok/a.txt": b"a"}, hard={"ok/h": "../../etc/passwd"}),
                         "'..'"),
}


@pytest.mark.parametrize("case", sorted(_UNSAFE))
def test_unsafe_archives_are_refused_and_nothing_is_left(case, server, tmp_path):
    filename, kind, build, why = _UNSAFE[case]
    data = build()
    server.state.files[filename] = data
    parent = tmp_path / "a" / "b"
    parent.mkdir(parents=True)
    with pytest.raises(ArchiveError, match=why):
        fetch(_entry(filename, kind, f"{server.base}/{filename}"), parent / "ds", sha256=_sha(data),
              progress=False, echo=lambda s: None, retries=0)
    assert _leftovers(parent) == []
    assert not [p for p in tmp_path.rglob("*") if "evil" in p.name]


def test_zip_symlinks_are_refused_and_links_inside_are_kept(tmp_path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        info = zipfile.ZipInfo("link")
        info.external_attr = (0o120777 << 16)
        zf.writestr(info, "/etc/passwd")
    (tmp_path / "z.zip").write_bytes(buf.getvalue())
    (tmp_path / "out").mkdir()
    with pytest.raises(ArchiveError, match="symbolic link"):
        safe_extract(tmp_path / "z.zip", "zip", tmp_path / "out")
    (tmp_path / "t.tgz").write_bytes(_tgz({"top/d/a.txt": b"A"}, links={"top/l": "d/a.txt"},
                                          hard={"top/h": "top/d/a.txt"}))
    (tmp_path / "out2").mkdir()
    assert safe_extract(tmp_path / "t.tgz", "tgz", tmp_path / "out2", strip="top") == 2
    assert (tmp_path / "out2" / "l").read_text() == "A" and (tmp_path / "out2" / "h").read_text() == "A"
    with pytest.raises(ArchiveError, match="not inside the expected top folder other/"):
        safe_extract(tmp_path / "t.tgz", "tgz", tmp_path / "out2", strip="other")


# ----------------------------------------------------------------------------- the target folder


def test_target_folder_rules(server, tmp_path, capsys):
    data = kitti_selection_zip()
    server.state.files["data_depth_selection.zip"] = data
    full = tmp_path / "full"
    full.mkdir()
    (full / "mine.txt").write_text("keep me")
    assert main(["data", "fetch", "kitti-depth-selection", "--to", str(full), "--mirror", server.base, "-q"]) == 2
    assert "exists and is not empty" in capsys.readouterr().err and (full / "mine.txt").read_text() == "keep me"
    empty = tmp_path / "empty"
    empty.mkdir()
    fetch("kitti-depth-selection", empty, mirror=server.base, progress=False, echo=lambda s: None)
    assert (empty / "val_selection_cropped").is_dir()
    with pytest.raises(ConfigError, match="holds the fetched dataset 'kitti-depth-selection', not tum-fr1-desk"):
        fetch("tum-fr1-desk", empty, mirror=server.base, progress=False, echo=lambda s: None)
    assert main(["data", "fetch", "--to", str(tmp_path / "x")]) == 2
    assert "give a dataset name" in capsys.readouterr().err
    assert main(["data", "fetch", "nyuv2-labeled", "--to", str(tmp_path / "x"), "--sha256", "ab" * 32]) == 2
    assert "give FILE=HEX for each" in capsys.readouterr().err
