"""Typed options: each method's dataclass is the list of keys it reads; values are validated with messages that
name the key, the value and what is allowed."""
import re
from pathlib import Path

import pytest

from inference.evaluation.methods import METHODS, check_options, resolve
from inference.options import CvRecentOptions, Options, SamplerOptions, parse_options

ROOT = Path(__file__).resolve().parent.parent


def test_every_method_declares_an_options_class():
    for name, method in METHODS.items():
        assert issubclass(method.options, Options), name


def test_defaults_and_parsing():
    assert SamplerOptions.parse({}) == SamplerOptions()
    opts = SamplerOptions.parse({"forward": "sample", "workers": 2, "l": None, "m": 3})   # m: another method's
    assert (opts.forward, opts.workers, opts.l) == ("sample", 2, None)
    assert CvRecentOptions.parse({"m": 4.0}).m == 4 and isinstance(CvRecentOptions.parse({"m": 4.0}).m, int)


@pytest.mark.parametrize("raw, pattern", [
    ({"m": -1}, r"option 'm' = -1 is not allowed .*1 <= an integer <= 29"),
    ({"m": 2.5}, r"option 'm' = 2.5"),
    ({"m": True}, r"option 'm' = True"),
    ({"m": "10"}, r"option 'm' = '10'"),
])
def test_bad_cv_recent_values(raw, pattern):
    with pytest.raises(ValueError, match=pattern):
        check_options(["cv-recent"], raw)


@pytest.mark.parametrize("raw, pattern", [
    ({"forward": "nope"}, r"option 'forward' = 'nope' .*'posterior-mean' \| 'sample'"),
    ({"dtype": "float16"}, r"option 'dtype' = 'float16' .*'float32' \| 'float64'"),
    ({"refine_fraction": 5}, r"option 'refine_fraction' = 5 .*0.0 <= a number <= 1.0"),
    ({"workers": 0}, r"option 'workers' = 0 .*1 <= an integer <= 256"),
    ({"chunk_size": 0}, r"option 'chunk_size' = 0"),
    ({"collapse_fraction": float("nan")}, r"option 'collapse_fraction' = nan"),
])
def test_bad_sampler_values(raw, pattern):
    with pytest.raises(ValueError, match=pattern):
        check_options(["osp"], raw)


def test_unknown_keys_and_non_objects():
    with pytest.raises(ValueError, match=r"\['sampler'\] are read by none of the methods \['osp'\]"):
        check_options(["osp"], {"sampler": "compat"})          # the compat sampler is a method of its own now
    with pytest.raises(ValueError, match="must be a JSON object"):
        parse_options([1, 2], {"osp": SamplerOptions})
    with pytest.raises(ValueError, match="unknown method"):
        check_options(["osp-typo"], {})


def test_paper_compat_resolves_to_the_compat_twins():
    assert resolve("osp", paper_compat=True) is METHODS["osp-compat"]
    assert resolve("osp-av", paper_compat=True) is METHODS["osp-av-compat"]
    assert resolve("cv", paper_compat=True) is METHODS["cv"]
    check_options(["osp"], {"fallback": "none"}, paper_compat=True)    # a compat option
    with pytest.raises(ValueError, match="read by none"):
        check_options(["osp"], {"fallback": "none"})


def test_no_predictor_reads_options_by_dict_get():
    """Options are read as attributes of their class, so a key a predictor reads is always declared."""
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / "inference").rglob("*.py")
                 if re.search(r"\boptions\.get\(|\bopts?\.get\(", p.read_text())]
    assert not offenders, offenders
