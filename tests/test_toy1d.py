from qguide.toy1d import run_toy


def test_toy_q_guided_beats_random_3x():
    r = run_toy()
    assert abs(r.random_rmse - 0.392) < 0.05  # the paper's random figure
    assert r.adaptive.size == 15
    assert r.random_rmse >= 3 * r.adaptive_rmse


def test_toy_plot(tmp_path):
    from qguide.toy1d import plot_toy

    r = run_toy(J=20)
    plot_toy(r, tmp_path / "fig.png")
    assert (tmp_path / "fig.png").read_bytes()[:4] == b"\x89PNG"
