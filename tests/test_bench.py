"""``osp-pyro bench``: what each bench times and reports (not how fast: speed lives in the benches themselves)."""
from __future__ import annotations

import pytest

import osp_pyro.data
from inference.cli import bench
from inference.cli.config import BenchArgs
from osp_pyro.simulate import simulate_scene

pytestmark = pytest.mark.usefixtures("one_thread")


def test_bench_fit_times_the_default_route_as_osp_pyro_fit_runs_it(monkeypatch):
    """bench fit runs ``fit_route`` with the CLI's defaults (svi-map, 4 x 2 scale classes) and reports its method,
    its scale classes and the seconds, the table's loading included (here a small simulated table)."""
    from inference.fit import DEFAULT_CLASSES, DEFAULT_FIT_METHOD, DEFAULT_PAST_CLASSES
    from inference.fit.routes import fit_route
    table = simulate_scene(n_clips=1, pedestrians_per_clip=8, clip_seconds=20.0, track_seconds=(8.5, 10.0),
                           seed=4).table
    monkeypatch.setattr(osp_pyro.data, "load", lambda *a, **k: table)
    got = bench.bench_fit(BenchArgs(what="fit"))
    assert got["method"] == DEFAULT_FIT_METHOD == "svi-map"
    assert got["scale_classes"] == DEFAULT_CLASSES * DEFAULT_PAST_CLASSES
    assert got["seconds"] >= got["fit_seconds"] > 0 and round(got["refitted_at_sigma_x"], 6) == got["sigma_x"]
    want = fit_route(table, DEFAULT_FIT_METHOD, seed=0, scale_classes=DEFAULT_CLASSES).params
    assert got["u"] == [round(x, 4) for x in want.u] and got["sigma_v"] == round(want.sigma_v, 6)


def test_bench_predict_times_the_default_fits_preset_unless_told(monkeypatch):
    monkeypatch.delenv("OSP_BENCH_PARAMS", raising=False)
    assert bench.bench_params(BenchArgs()) == bench.DEFAULT_BENCH_PARAMS == "osp-pyro-dut"
    assert bench.bench_params(BenchArgs(params="anderson2020-ind")) == "anderson2020-ind"
    monkeypatch.setenv("OSP_BENCH_PARAMS", "anderson2020-dut")
    assert bench.bench_params(BenchArgs(params=None)) == "anderson2020-dut"


FAKE_PREDICT = '''
import time
import baselines.velocity_model, misc.sf_predictions   # the lines the set-up rewrites: a SyntaxError unless it did
def predict(ped_obs, vic_obs, dataset_id, datafile_id, n_steps, parameters):
    t = time.process_time()
    while time.process_time() - t < 0.002 * ped_obs.shape[1]:
        pass
'''
FAKE_DATASET = '''
import numpy as np
class AgentType:
    ped = 0
class _Dataset:
    def __len__(self):
        return 6
    def get_df(self, i):
        return np.zeros((80, 1 + i % 2, 2)), np.zeros((80, 1, 2)), 0, i
def process_data2datasets(data_dir, n_obs, n_pred, dataset_id2file_id_list, valid_ids_kwargs):
    assert (n_obs, n_pred) == (30, 50)
    return _Dataset()
'''


def test_bench_predict_times_the_original_first_from_a_copy_it_sets_up(tmp_path):
    """``--original``: ``benchmarks/original.py`` copies the checkout, rewrites its two Python 3.7 lines in the copy
    (the checkout untouched; the stand-in imports both) and times ``ss_model.predict.predict`` per pedestrian-window (here a stand-in with the
    original's layout that burns 2 ms of CPU per pedestrian); ``beside_original`` is the speed-up per core."""
    co = tmp_path / "osp"
    for rel, text in {"ss_model/predict.py": FAKE_PREDICT, "ss_model/predict_utils.py":
                      "def make_parameters_ind_train():\n    return {}\n", "utils/tt_dataset.py": FAKE_DATASET,
                      "baselines/velocity_model.py": "def f():\n    " + ORIGINAL_LINES[0] + "\n",
                      "misc/sf_predictions.py": "def g():\n    " + ORIGINAL_LINES[1] + "\n"}.items():
        (co / rel).parent.mkdir(parents=True, exist_ok=True)
        (co / rel).write_text(text)
    got = bench.time_original(str(co), 2)
    assert (got["scene_windows"], got["pedestrian_windows"], got["every"]) == (3, 3, 2)   # windows 0, 2, 4
    assert 2.0 <= got["ms_per_pedestrian_window_cpu"] < 50.0
    assert ORIGINAL_LINES[0] in (co / "baselines/velocity_model.py").read_text()        # the checkout untouched
    row = bench.beside_original(got, got["ms_per_pedestrian_window_cpu"] / 4)
    assert row["ratio_to_original"] == 4.0 and row["original_ms_per_window"] == got["ms_per_pedestrian_window_cpu"]


ORIGINAL_LINES = ("return (*ut.single_prediction2probabilistic_format(xy_hat)), {'duration': time()-t0}",
                  "return (*ut.single_prediction2probabilistic_format(merged_preds)), {'duration': td}")


def test_bench_original_refuses_what_is_not_the_original_before_any_work(tmp_path, capsys):
    from inference.cli.main import main
    assert main(["bench", "predict", "--original", str(tmp_path)]) == 2
    assert "not a checkout of umautobots/osp" in capsys.readouterr().err
    assert main(["bench", "fit", "--original", str(tmp_path)]) == 2
    assert "only bench predict times the original" in capsys.readouterr().err


def test_the_dask_runs_counts_sum_as_run_chunks_does_a_count_only_some_chunks_have_included():
    """bench predict --scheduler: the tasks' diagnostics summed like ``run_chunks``' (``step_gain``, the windows
    the gain-h step refined, is in a chunk's info only where one was: a KeyError before), and a real difference is
    still an error."""
    forked = {"n_windows": 6, "collapsed": 1, "step_gain": 2, "ess_sum": 300.0}
    tasks = [{"n_windows": 2, "collapsed": 0, "ess_sum": 100.0},
             {"n_windows": 2, "collapsed": 1, "step_gain": 2, "ess_sum": 120.0},
             {"n_windows": 2, "collapsed": 0, "ess_sum": 80.0}]
    bench.check_same_counts(tasks, forked)
    with pytest.raises(RuntimeError, match="differ"):
        bench.check_same_counts(tasks[:2] + [{**tasks[2], "step_gain": 1}], forked)
    with pytest.raises(RuntimeError, match="differ"):
        bench.check_same_counts(tasks[:2] + [{**tasks[2], "ess_sum": 81.0}], forked)
