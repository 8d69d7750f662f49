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
