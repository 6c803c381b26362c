"""Settings: required roots, the token, derived timings."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from services.synth.config import Settings


@pytest.fixture
def clean_env(monkeypatch):
    for key in ("SYNTH_DATA_ROOT", "SYNTH_OUTPUT_ROOT", "SYNTH_API_TOKEN", "SYNTH_HEARTBEAT_S"):
        monkeypatch.delenv(key, raising=False)
    return monkeypatch


def test_roots_are_required(clean_env):
    with pytest.raises(ValidationError) as e:
        Settings()
    assert {err["loc"][0] for err in e.value.errors()} == {"data_root", "output_root"}


def test_data_root_must_be_a_folder(clean_env, tmp_path):
    with pytest.raises(ValidationError, match="data_root"):
        Settings(data_root=tmp_path / "absent", output_root=tmp_path)


@pytest.mark.parametrize("value,expected", [("", None), ("abc", "abc")])
def test_empty_token_means_no_token(clean_env, tmp_path, value, expected):
    clean_env.setenv("SYNTH_API_TOKEN", value)
    token = Settings(data_root=tmp_path, output_root=tmp_path).api_token
    assert (token and token.get_secret_value()) == expected


@pytest.mark.parametrize("heartbeat,lease", [(10.0, 30), (0.3, 1), (0.1, 1), (2.5, 8)])
def test_lease_is_three_heartbeats(clean_env, tmp_path, heartbeat, lease):
    assert Settings(data_root=tmp_path, output_root=tmp_path, heartbeat_s=heartbeat).lease_s == lease
