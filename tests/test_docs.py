"""The documents: the README is a front door, every example in it and in docs/ runs as written, every
``osp-pyro`` command in them parses, every results page equals its rendering from the committed JSON, and
every public name has an API entry.

The docs build itself (Sphinx, warnings as errors) runs in ``.ci/run``, not here: it is a build, not a test.
"""
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

import inference
import osp_pyro

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import pages  # noqa: E402

DOC_PAGES = sorted((ROOT / "docs").rglob("*.md"))
PAGES_WITH_CODE = [ROOT / "README.md"] + [p for p in DOC_PAGES if "_build" not in p.parts]
FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)


def blocks(path: Path, language: str) -> list[str]:
    return [body for lang, body in FENCE.findall(path.read_text()) if lang == language]


def name(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


# -- the README --------------------------------------------------------------------------------------------------

def test_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    commands = blocks(ROOT / "README.md", "bash")[0]
    for command in ("./setup.sh", ".venv/bin/osp-pyro predict", ".venv/bin/python -m pytest -q"):
        assert command in commands
    assert "sphinx -W" in text and "arXiv:2006.00962" in text and "xr.open_zarr" in text


@pytest.mark.parametrize("path", [ROOT / "README.md", ROOT / "CONTRIBUTING.md", ROOT / "CHANGELOG.md"], ids=name)
def test_relative_links_resolve(path):
    for target in re.findall(r"\]\(([^)#]+?)(?:#[^)]*)?\)", path.read_text()):
        if not re.match(r"\w+://", target):
            assert (path.parent / target).exists(), f"{name(path)} links to {target}, which does not exist"


# -- examples run as written ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def workdir(tmp_path_factory, data_root):
    """A fresh directory in which the README's main job has run (``osp-pyro predict``, no arguments), as a
    newcomer's clone would be: the examples that open ``outputs/predictions.zarr`` read its forecast."""
    work = tmp_path_factory.mktemp("newcomer")
    env = {**os.environ, "OSP_DATA_DIR": str(data_root), "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-m", "inference.cli.main", "predict", "--no-progress"], cwd=work,
                         env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert (work / "outputs" / "predictions.zarr").is_dir(), run.stdout
    return work


def run_python(script: str, work: Path, data_root: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OSP_DATA_DIR": str(data_root), "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-c", script], cwd=work, env=env, capture_output=True, text=True,
                          timeout=600)


# The README's API script is run by tests/test_public_api.py (with its printed output checked); the docs repeat it
# in getting started. It is left out here so that the suite loads all of DUT for it once.
def api_script() -> str:
    text = (ROOT / "README.md").read_text()
    return FENCE.search(text[text.index("## Python API"):]).group(2)


# One process runs every page's script, each in a fresh namespace, so torch and pyro are imported once.
DRIVER = """
import json, sys, traceback
failures = {}
for page, script in json.loads(sys.stdin.read()).items():
    try:
        exec(compile(script, page, "exec"), {"__name__": "__main__"})
    except BaseException:
        failures[page] = traceback.format_exc()[-3000:]
print("FAILURES" + json.dumps(failures))
"""


def test_python_examples_run(workdir, data_root):
    """Each page's Python blocks, in order, as one script (a later block may use a file an earlier one wrote)."""
    import json
    scripts = {name(p): "\n".join(b for b in blocks(p, "python") if b != api_script()) for p in PAGES_WITH_CODE}
    scripts = {page: script for page, script in scripts.items() if script.strip()}
    assert len(scripts) >= 6, sorted(scripts)
    env = {**os.environ, "OSP_DATA_DIR": str(data_root), "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    run = subprocess.run([sys.executable, "-c", DRIVER], input=json.dumps(scripts), cwd=workdir, env=env,
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0 and "FAILURES" in run.stdout, run.stderr[-3000:]
    failures = json.loads(run.stdout.rsplit("FAILURES", 1)[1])
    assert not failures, "\n\n".join(f"{page}:\n{tb}" for page, tb in failures.items())


def test_shown_output_is_produced(workdir, data_root):
    """A ```text block right after a ```python block shows that block's output: it is what the block prints."""
    checked = 0
    for path in PAGES_WITH_CODE:
        for code, shown in re.findall(r"^```python\n(.*?)^```\n\n```text\n(.*?)^```", path.read_text(), re.S | re.M):
            run = run_python(code, workdir, data_root)
            assert run.returncode == 0, run.stderr
            printed = "\n".join(line.rstrip() for line in run.stdout.strip("\n").splitlines())
            assert printed == shown.strip("\n"), f"{name(path)}: the shown output is not what the code prints"
            checked += 1
    assert checked >= 1                         # the model page's trace shapes


def cli_commands(path: Path) -> list[list[str]]:
    """Every ``osp-pyro`` command of a page's bash blocks, continuation lines joined, comments dropped."""
    commands = []
    for body in blocks(path, "bash"):
        for line in body.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            for i, word in enumerate(words):
                if word.endswith("osp-pyro") and i + 1 < len(words):
                    commands.append(words[i + 1:])
                    break
    return commands


ALL_COMMANDS = [(name(p), c) for p in PAGES_WITH_CODE + [ROOT / "CONTRIBUTING.md"] for c in cli_commands(p)]


@pytest.mark.parametrize("page, command", ALL_COMMANDS, ids=[f"{p}:{' '.join(c[:2])}" for p, c in ALL_COMMANDS])
def test_cli_commands_parse(page, command):
    """The CLI's own parser accepts every documented command, and its methods and parameters exist."""
    from inference.cli.main import build_parser
    args = build_parser().parse_args(command)
    methods = getattr(args, "method", None) or []
    for method in [methods] if isinstance(methods, str) else methods:
        if command[0] in ("evaluate", "predict"):
            assert method in inference.METHODS, f"{page}: unknown method {method}"
    params = getattr(args, "params", None)
    if params and not params.endswith(".json") and not params.startswith("cv:"):
        assert params in osp_pyro.PRESETS, f"{page}: unknown preset {params}"


def test_the_pages_have_commands():
    assert len(ALL_COMMANDS) >= 20


# -- results that cannot drift --------------------------------------------------------------------------------------

def test_results_pages_equal_their_rendering():
    """Every results page and the README's headline block are what benchmarks/ renders from the committed JSON:
    re-run ``.venv/bin/python benchmarks/render.py`` after changing a renderer or a JSON."""
    texts = pages.rendered()
    for path, text in texts.items():
        assert path.exists() and path.read_text() == text, f"{name(path)} differs from its rendering"
    generated = {p for p in texts if p.parent == ROOT / "docs" / "results"}
    written_by_hand = set((ROOT / "docs" / "results").glob("*.md")) - generated
    assert written_by_hand == {ROOT / "docs" / "results" / "index.md"}, written_by_hand


def test_results_json_is_stamped():
    for path in (ROOT / "docs" / "results").glob("*.json"):
        data = pages.common.read(path.stem)
        # the command that reproduces it: the CLI, or the script itself where no CLI command measures it
        assert data["commands"] and all(c.startswith(("osp-pyro ", f"PYTHONPATH=$PWD .venv/bin/python benchmarks/{path.stem}.py"))
                                        for c in data["commands"]), path.name
        assert re.fullmatch(r"[0-9a-f]{7,40}(-dirty)?", data["version"]) and data["cores"] >= 1, path.name
        assert path.stem in pages.registry(), f"{path.name} is rendered by no page"


def test_a_page_says_when_its_script_has_not_run(tmp_path, monkeypatch):
    monkeypatch.setattr(pages.common, "RESULTS", tmp_path)
    (text,) = pages.common.page_texts({"x": ("X", lambda data: "never")}, "no_such_script").values()
    assert "Not yet measured by this script" in text and "benchmarks/no_such_script.py" in text


def test_no_measured_figure_in_the_hand_written_pages():
    """The guide, model, inference and metrics pages state settings (10 Hz, 100 samples), not measurements: no
    decimal number of metres, seconds or nats outside code blocks and equations."""
    measured = re.compile(r"\b\d+\.\d+\s*(m|s|nats|%|x)\b")
    for path in DOC_PAGES + [ROOT / "README.md"]:
        if "results" in path.parts or "_build" in path.parts or path.name in ("errors.md", "design.md"):
            continue
        text = pages.without_blocks(path.read_text())                   # the README's rendered blocks
        prose = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
        prose = re.sub(r"\$\$.*?\$\$|\$[^$]*\$|`[^`]*`", "", prose, flags=re.S)
        hits = [m.group(0) for m in measured.finditer(prose) if m.group(0) not in ("0.1 s", "0.5 m")]
        assert not hits, f"{name(path)}: {hits}"


# -- the API reference ------------------------------------------------------------------------------------------------

def test_every_public_name_has_an_api_entry():
    sys.path.insert(0, str(ROOT / "docs"))
    import conf
    conf.write_api_pages()
    for module in (osp_pyro, inference):
        page = (ROOT / "docs" / "api" / f"{module.__name__}.rst").read_text()
        listed = set(re.findall(r"^   (\w+)$", page, re.M))
        assert listed == set(module.__all__), module.__name__
        for public in module.__all__:
            obj = getattr(module, public)
            if callable(obj):
                assert (obj.__doc__ or "").strip(), f"{module.__name__}.{public} has no docstring"
