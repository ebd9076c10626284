"""``python -m qguide.data.synthetic``: regenerate docs/synthetic_frames.png (four 320x192 frames)."""

from pathlib import Path

from qguide.data.synthetic import render_preview, synthesize_frame

if __name__ == "__main__":  # pragma: no cover - a maintenance command
    _out = Path(__file__).resolve().parents[4] / "docs" / "synthetic_frames.png"
    render_preview([synthesize_frame(320, 192, s) for s in range(4)], _out)
    print(_out)
