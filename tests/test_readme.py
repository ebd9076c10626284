"""The README's Python examples run as they are written."""

import os
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)


def test_readme_has_python_examples():
    assert len(_blocks()) >= 2


def test_readme_python_examples_run(tmp_path):
    code = "\n\n".join(_blocks())
    script = tmp_path / "readme_examples.py"
    script.write_text(code, encoding="utf-8")
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                       env=env)
    assert r.returncode == 0, r.stderr[-3000:]


def _bash_lines(prefix: str) -> list[str]:
    blocks = re.findall(r"```bash\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)
    return [ln.split("#")[0].strip() for b in blocks for ln in b.splitlines() if ln.startswith(prefix)]


def test_readme_pretrained_sample_example_runs(tmp_path):
    """`qguide sample --model <shipped indoor model> --rgb some_frame.jpg ...` as the README writes it,
    on a fresh folder with no run: exactly 1% of the frame's pixels in the mask and the CSV."""
    import numpy as np
    from PIL import Image

    from qguide.data.synthetic import synthesize_frame

    (line,) = _bash_lines("qguide sample --model indoor")
    f = synthesize_frame(320, 240, seed=3)
    Image.fromarray(f.rgb).save(tmp_path / "some_frame.jpg", quality=92)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    args = line.split()[1:]
    r = subprocess.run([sys.executable, "-m", "qguide.cli", *args, "--quiet"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    mask = np.asarray(Image.open(tmp_path / "p" / "some_frame_mask.png")) > 0
    assert mask.shape == (240, 320) and int(mask.sum()) == round(0.01 * 240 * 320)
    rows = (tmp_path / "p" / "some_frame.csv").read_text().splitlines()
    assert rows[0].startswith("row,col") and len(rows) - 1 == int(mask.sum())


def test_readme_transfer_check_runs(tmp_path):
    """The README's check of a pretrained model on the user's own frames (`qguide simulate ... --against grid`):
    on frames in the reference layout it simulates both kinds and says which is better."""
    from qguide.data.convert import convert_dataset
    from qguide.data.frame import Frame
    from qguide.data.synthetic import synthesize_frame

    (line,) = _bash_lines("qguide simulate --model indoor")
    frames = []
    for i in range(2):  # street scenes scaled into the indoor sensor's range (DT 4 m)
        f = synthesize_frame(160, 120, seed=20 + i)
        frames.append(Frame(rgb=f.rgb, depth=(f.depth * 0.04).astype("float32"), name=f"f{i}"))
    convert_dataset({"test": frames}, tmp_path / "my_frames")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "qguide.cli", *line.split()[1:], "--quiet"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    verdict = [ln for ln in r.stdout.splitlines() if ln.startswith("importance vs grid: RMSE")]
    assert len(verdict) == 1 and ("better than grid" in verdict[0] or "worse than grid" in verdict[0])
    assert "simulated 2 frames" in r.stdout


def test_readme_links_resolve():
    """Every relative link of the README (into docs/, the figure) names a file of the checkout."""
    text = README.read_text(encoding="utf-8")
    links = [t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text) if "://" not in t]
    assert any(t.startswith("docs/") for t in links)
    missing = [t for t in links if t and not (README.parent / t).exists()]
    assert not missing, missing


def test_readme_stays_an_introduction():
    """The README introduces (what it is, the two commands, the method, examples, headline results);
    the manual is docs/ (issue 28: at most about 150 lines)."""
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 150
    assert text.index("make demo") < text.index("## ") and "make test" in text.split("## ")[0]
