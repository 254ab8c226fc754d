"""The method registry: an option no requested method reads is an error; collapsed weights are reported."""
import re

import pytest
import torch

from inference.evaluation.evaluate import evaluate
from inference.evaluation.methods import check_options
from inference.types import PredictConfig
from osp_pyro.data import make_windows
from osp_pyro.simulate import embedded_scene

pytestmark = pytest.mark.usefixtures("one_thread")


def test_unknown_option_is_an_error_naming_it():
    windows = make_windows(embedded_scene().table)
    with pytest.raises(ValueError, match=r"velocity_spread.*none of the methods \['cv', 'osp'\]"):
        evaluate(windows, ["cv", "osp"], embedded_scene().params, PredictConfig(options={"velocity_spread": 0}),
                 progress=False)
    with pytest.raises(ValueError, match=r"\['m'\].*none of the methods \['osp'\]"):
        check_options(["osp"], {"m": 10})                # cv-recent's option, but cv-recent is not requested
    check_options(["cv-recent", "osp"], {"m": 10, "forward": "sample"})
    with pytest.raises(ValueError, match="unknown method"):
        check_options(["osp-typo"], {})


def test_collapsed_weights_are_reported(caplog):
    """With the q = 1 proposal alone (``refine_fraction`` 0), the embedded scene's strong yielding collapses some
    windows' weights: the count is reported, and it is the number of windows whose ESS is below 5 % of K."""
    from inference.evaluation.evaluate import run_method
    from inference.sampling import predict_osp
    scene = embedded_scene()
    windows = make_windows(scene.table)
    windows = windows.select(torch.arange(0, len(windows), 8))
    config = PredictConfig(n_samples=100, options={"refine_fraction": 0.0})
    n_low = int((predict_osp(windows, scene.params, config).ess < 5.0).sum())
    assert n_low > 0
    res = run_method("osp", windows, scene.params, config, chunk_size=50, progress=False)
    assert res.info["collapsed"] == n_low
    assert f"weights collapsed (ESS below the collapse fraction of K) in {n_low} of {len(windows)}" \
        in caplog.text                                   # a logging note (the CLI shows it on stderr)


def test_predict_cli_passes_the_method_options(tmp_path, capsys):
    """``osp-pyro predict --options``: the q = 1 proposal alone (``refine_fraction`` 0) leaves more collapsed
    windows on the embedded scene than the default; an option the method does not read is an error naming it."""
    from inference.cli.main import main

    def collapsed(*extra):
        assert main(["predict", "--out", str(tmp_path / "p.parquet"), *extra]) == 0
        return int(re.search(r"collapsed \(ESS below 5 % of K\) in (\d+)", capsys.readouterr().out).group(1))

    alone, refined = collapsed("--options", '{"refine_fraction": 0}'), collapsed()
    assert refined < alone
    assert main(["predict", "--options", '{"velocity_spread": 1}', "--out", str(tmp_path / "q.csv")]) == 2
    assert "velocity_spread" in capsys.readouterr().err


def test_the_command_line_process_freezes_its_imports_and_ends_with_its_handlers_run(tmp_path, capsys):
    """``osp-pyro`` (``main()``, this process's command line) imports the model and the command with the garbage
    collector off and freezes what they made (``one_command_process``), then ends at once with the command's exit
    status, its exit handlers run and its output flushed (``end_process``); ``main(argv)`` called in-process, as
    here, returns and leaves the collector as it was."""
    import gc
    import subprocess
    import sys

    from inference.cli.main import main
    missing = str(tmp_path / "missing.csv")
    frozen = gc.get_freeze_count()
    assert main(["data", "--data", missing]) == 2                              # a quick failing command
    assert gc.get_freeze_count() == frozen and gc.isenabled()
    capsys.readouterr()
    code = ("import atexit, gc, sys; from inference.cli.main import main; "
            "atexit.register(lambda: print('frozen', gc.get_freeze_count(), gc.isenabled(), 'torch' in sys.modules)); "
            f"sys.argv = ['osp-pyro', 'data', '--data', {missing!r}]; main(); print('main returned')")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 2 and "osp-pyro data: error:" in run.stderr, run
    word, count, enabled, torch_loaded = run.stdout.split()       # the handler ran, its line flushed, nothing after
    assert word == "frozen" and int(count) > 100_000 and enabled == "True" and torch_loaded == "True"


def test_a_small_run_is_one_batch_per_worker_and_a_large_one_chunks_of_chunk():
    """``osp-pyro predict``'s batches (the store's chunks): the main job's 1,097 windows on 2 workers are 2 batches
    (no worker waits for a second one), a large run batches of ``CHUNK``, one process one batch up to it."""
    from inference.cli.predict import CHUNK, batch_size
    assert batch_size(1097, 2) == 549 and -(-1097 // batch_size(1097, 2)) == 2
    assert batch_size(10 ** 6, 2) == CHUNK and batch_size(10 ** 6, 1) == CHUNK
    assert batch_size(1097, 1) == 1097 and batch_size(1, 4) == 1 and batch_size(0, 2) == 1
