"""API keys: the key file format and the Authorization header check."""

from __future__ import annotations

from pathlib import Path

import pytest

from geco_server.runtime.auth import authorized, load_api_keys

KEYS = frozenset({"k-alpha-123", "k-beta-456"})


def test_load_api_keys_strips_and_skips_comments_and_blanks(tmp_path: Path) -> None:
    path = tmp_path / "keys.txt"
    path.write_text("# robots\n\n  k-alpha-123  \r\n\t\n# k-commented\nk-beta-456\nk-beta-456\n")
    assert load_api_keys(path) == KEYS
    assert load_api_keys(str(path)) == KEYS


def test_missing_file_names_the_path(tmp_path: Path) -> None:
    path = tmp_path / "nope.txt"
    with pytest.raises(ValueError, match=r"nope\.txt"):
        load_api_keys(path)


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n   # another\n"])
def test_file_without_keys_is_refused(tmp_path: Path, text: str) -> None:
    path = tmp_path / "empty.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=r"empty\.txt.*holds no key"):
        load_api_keys(path)


def test_key_with_inner_whitespace_is_refused_without_echoing_it(tmp_path: Path) -> None:
    path = tmp_path / "keys.txt"
    path.write_text("good-key\nsecret part-two\n")
    with pytest.raises(ValueError, match="line 2") as err:
        load_api_keys(path)
    assert "secret" not in str(err.value)


@pytest.mark.parametrize(
    "header",
    [
        "Api-Key k-alpha-123",  # openpi_client's form
        "api-key k-beta-456",
        "API-KEY k-alpha-123",
        "Bearer k-beta-456",
        "bearer k-alpha-123",
        "  Bearer   k-alpha-123  ",
    ],
)
def test_accepted_headers(header: str) -> None:
    assert authorized(header, KEYS)


@pytest.mark.parametrize(
    "header",
    [
        None,
        "",
        "k-alpha-123",  # no scheme
        "Api-Key",  # no key
        "Api-Key ",
        "Basic k-alpha-123",
        "Api-Key k-alpha-12",  # a prefix of a key
        "Api-Key k-alpha-1234",
        "Api-Key K-ALPHA-123",  # keys are case-sensitive
        "Api-Key k-alpha-123 extra",
        "Api-Key k-alpha-123\udcff",  # undecodable junk must not raise
        "Bearer ключ",
    ],
)
def test_refused_headers(header: str | None) -> None:
    assert not authorized(header, KEYS)


@pytest.mark.parametrize("header", [None, "", "Basic whatever", "Api-Key anything"])
def test_no_keys_means_no_authentication(header: str | None) -> None:
    assert authorized(header, frozenset())
