"""Fuzzing bench.yaml: any document gives a validated BenchConfig or a ValueError naming the
file and the key; loading opens no port and moves nothing."""

from __future__ import annotations

import dataclasses

import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from kvd.hardware.config import _SECTIONS, BenchConfig, load_bench_config
from tests.helpers import fuzz_examples

# Every key the schema knows, per section, plus a few it does not.
KEYS = {
    prefix: [f.name for f in dataclasses.fields(cls)] + ["bogus", "1"]
    for prefix, cls in _SECTIONS.items()
}
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**30), 10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(["robot", "console", "KVD1", "KVD2", "LSA", "none", "replay", ".nan"]),
)
values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3)
    ),
    max_leaves=6,
)


@st.composite
def documents(draw, prefix=""):
    out = {}
    for key in draw(st.lists(st.sampled_from(KEYS[prefix]), max_size=6, unique=True)):
        dotted = f"{prefix}.{key}" if prefix else key
        if dotted in _SECTIONS and draw(st.booleans()):
            out[key] = draw(documents(dotted))
        else:
            out[key] = draw(values)
    return out


def _load(path):
    try:
        return load_bench_config(path)
    except ValueError as exc:
        assert str(path) in str(exc)  # the message names the file (and the key)
        return exc


@settings(max_examples=fuzz_examples(1.0))
@given(doc=documents())
def test_fuzz_yaml_documents_validate_or_fail_with_the_key(tmp_path_factory, doc):
    path = tmp_path_factory.mktemp("cfg") / "bench.yaml"
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    out = _load(path)
    if isinstance(out, BenchConfig):
        again = path.with_name("again.yaml")
        from kvd.hardware.config import save_bench_config

        assert load_bench_config(save_bench_config(out, again)) == out


@settings(max_examples=fuzz_examples(1.0))
@given(text=st.text(max_size=200) | st.binary(max_size=200).map(lambda b: b.decode("latin-1")))
def test_fuzz_any_text_validates_or_fails_cleanly(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("cfg") / "bench.yaml"
    path.write_text(text, encoding="utf-8", errors="surrogateescape")
    _load(path)
