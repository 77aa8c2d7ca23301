import argparse

import pytest

from geco_server.runtime.settings import ServerSettings, add_arguments, settings_from


def _parse(argv, environ):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return settings_from(parser.parse_args(argv), environ)


def test_defaults_bind_loopback_on_triton_ports():
    settings = _parse([], {})
    assert settings == ServerSettings()
    assert settings.host == "127.0.0.1" and settings.http_port == 8000


def test_environment_sets_defaults_and_flags_win():
    environ = {"GECO_MAX_BATCH_SIZE": "8", "GECO_SKIP_BAD_MODELS": "true", "GECO_HOST": "0.0.0.0"}
    settings = _parse(["--max-batch-size", "4"], environ)
    assert settings.max_batch_size == 4
    assert settings.skip_bad_models is True
    assert settings.host == "0.0.0.0"


@pytest.mark.parametrize(
    ("environ", "words"),
    [
        ({"GECO_MAX_BATCH_SIZE": "many"}, "GECO_MAX_BATCH_SIZE='many' is not a valid int"),
        ({"GECO_SKIP_BAD_MODELS": "perhaps"}, "not a boolean"),
        ({"GECO_BATCHING": "sometimes"}, "not one of"),
    ],
)
def test_bad_environment_values_name_the_variable(environ, words):
    with pytest.raises(ValueError, match=words):
        _parse([], environ)


def test_bad_flag_values_are_refused(capsys):
    with pytest.raises(SystemExit):
        _parse(["--batching", "sometimes"], {})
    assert "invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("changes", "words"),
    [
        ({"device": "tpu"}, "--device must be cpu, cuda or cuda:N"),
        ({"max_batch_size": 0}, "--max-batch-size must be > 0"),
        ({"batching": "sometimes"}, "--batching must be 'iteration', 'batch' or 'none'"),
        ({"http_port": 70000}, "--http-port"),
        ({"no_such_setting": 1}, "--no-such-setting"),
    ],
)
def test_replace_validates_again_and_names_the_flag(changes, words):
    settings = ServerSettings()
    with pytest.raises(ValueError, match=words):
        settings.replace(**changes)
    assert settings == ServerSettings()  # unchanged


def test_replace_returns_a_validated_copy_and_cuda_devices_are_accepted():
    settings = ServerSettings().replace(max_batch_size=4, device="cuda:1")
    assert (settings.max_batch_size, settings.device) == (4, "cuda:1")
    with pytest.raises(ValueError):  # frozen: settings change only through replace
        settings.max_batch_size = 2  # type: ignore[misc]
