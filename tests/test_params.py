"""Params files: a NaN or inf anywhere fails at load with a one-line reason naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.params import ParamsError, StackParams, load_params

FLOAT_KEYS = [
    (section, key)
    for section in StackParams.model_fields
    for key, value in getattr(StackParams(), section).model_dump().items()
    if isinstance(value, float)
]


def test_every_section_with_numbers_is_checked() -> None:
    assert {section for section, _ in FLOAT_KEYS} == set(StackParams.model_fields) - {"score"}  # score: no floats


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
@pytest.mark.parametrize(("section", "key"), FLOAT_KEYS)
def test_a_non_finite_number_fails_at_load_naming_the_key(tmp_path: Path, section: str, key: str, bad: str) -> None:
    path = tmp_path / "params.toml"
    path.write_text(f"[{section}]\n{key} = {bad}\n")
    with pytest.raises(ParamsError) as refused:
        load_params(path)
    message = str(refused.value)
    assert "\n" not in message and f"{section}.{key}" in message and str(path) in message
