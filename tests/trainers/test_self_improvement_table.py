"""The self-improvement table's summaries (no loop is run)."""
from torchrl_vfo.trainers.self_improvement import self_improvement_curves


def test_self_improvement_curves_average_the_same_seeds_at_every_iteration():
    """A seed still under way is kept apart (its iteration 0 does not join the finished seeds'
    mean), and loops from another seed dataset or init are other curves."""

    def row(seed, k, ret, seed_data="sibench_bc1", init="scratch"):
        return {"task": "Hopper-v5", "algorithm": "vfo_bin", "seed": float(seed), "iteration": float(k),
                "policy_return_mean": ret, "seed_data": seed_data, "init": init}

    rows = [row(0, 0, 100.0), row(0, 1, 300.0), row(1, 0, 200.0), row(1, 1, 500.0),  # two finished seeds
            row(2, 0, 1000.0),                                                        # one under way
            row(0, 0, 7.0, init="previous"), row(0, 0, 9.0, seed_data="sibench_bc2")]
    by_loop = {(c["seed_data"], c["init"]): c for c in self_improvement_curves(rows)}
    assert set(by_loop) == {("sibench_bc1", "scratch"), ("sibench_bc1", "previous"), ("sibench_bc2", "scratch")}
    main = by_loop["sibench_bc1", "scratch"]
    assert main["seeds"] == [0, 1] and main["iterations"] == [0, 1]
    assert main["mean"] == [150.0, 400.0] and main["std"] == [50.0, 100.0]
    assert main["running"] == [{0: 1000.0}]
    assert by_loop["sibench_bc1", "previous"]["mean"] == [7.0] and not by_loop["sibench_bc1", "previous"]["running"]
    # the seeds of a curve are those at its furthest iteration, however few
    (curve,) = self_improvement_curves([row(0, 0, 1.0), row(0, 1, 2.0), row(1, 0, 3.0), row(2, 0, 4.0)])
    assert curve["seeds"] == [0] and curve["mean"] == [1.0, 2.0] and curve["running"] == [{0: 3.0}, {0: 4.0}]


def test_self_improvement_figure_draws_the_mean_band_seed_data_and_expert(tmp_path, monkeypatch):
    """The figure's content, read from the figure before it is saved: per algorithm the mean over
    the finished seeds with a ± std band, a seed under way as its own line, the seed data's mean
    return (dashed) and the expert's (dotted)."""
    from torchrl_vfo.evaluation import plots

    drawn = {}
    finish = plots._finish_panels

    def capture(plt, fig, path, title):
        drawn["axes"] = fig.axes
        return finish(plt, fig, path, title)

    monkeypatch.setattr(plots, "_finish_panels", capture)

    def row(alg, seed, k, ret, data):
        return {"task": "Hopper-v5", "algorithm": alg, "seed": seed, "iteration": k, "policy_return_mean": ret,
                "dataset_return": data, "expert_return": 3000.0}

    rows = [row("vfo_bin", 0, 0, 100.0, 50.0), row("vfo_bin", 0, 1, 300.0, 90.0),
            row("vfo_bin", 1, 0, 200.0, 70.0), row("vfo_bin", 1, 1, 500.0, 120.0),
            row("vfo_bin", 2, 0, 900.0, 60.0),  # under way
            row("bc", 0, 0, 40.0, 50.0), row("bc", 0, 1, 30.0, 45.0)]
    path = plots.plot_self_improvement(rows, tmp_path / "si.png", labels={"vfo_bin": "VfO-bin"})
    assert path.stat().st_size > 0
    (ax,) = drawn["axes"]
    lines = {line.get_label(): line for line in ax.get_lines()}
    vfo = lines["VfO-bin (2 seeds; 1 under way)"]
    assert list(vfo.get_xdata()) == [0, 1] and list(vfo.get_ydata()) == [150.0, 400.0]
    running = [line for line in ax.get_lines() if line.get_linestyle() == "--" and list(line.get_xdata()) == [0]]
    assert len(running) == 1 and list(running[0].get_ydata()) == [900.0]
    assert list(lines["bc (1 seed)"].get_ydata()) == [40.0, 30.0]
    # the seed data: the mean of every seed's iteration-0 dataset return (50, 70, 60, 50)
    assert lines["seed data"].get_ydata()[0] == 57.5 and lines["seed data"].get_linestyle() == "--"
    assert lines["expert"].get_ydata()[0] == 3000.0 and lines["expert"].get_linestyle() == ":"
    # one ± std band per finished curve: VfO-bin's spans 150 - 50 to 400 + 100, BC's (1 seed) is its line
    bands = sorted((c.get_paths()[0].vertices[:, 1].min(), c.get_paths()[0].vertices[:, 1].max())
                   for c in ax.collections)
    assert bands == [(30.0, 40.0), (100.0, 500.0)]
