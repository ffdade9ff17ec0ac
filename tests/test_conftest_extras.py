"""The optional extras' skips (tests/conftest.py): a skip without SFPNET_REQUIRE_EXTRAS, a failure
with it (what .ci/run sets once it has installed the extras)."""

import pytest

from tests import conftest

MISSING = "sfpnet_jax_no_such_extra_module"


def test_missing_extra_skips_by_default(monkeypatch):
    monkeypatch.setattr(conftest, "REQUIRE_EXTRAS", False)
    with pytest.raises(pytest.skip.Exception, match="needs the x extra"):
        conftest.importorskip_extra(MISSING, reason="needs the x extra")


def test_missing_extra_fails_when_extras_are_required(monkeypatch):
    monkeypatch.setattr(conftest, "REQUIRE_EXTRAS", True)
    with pytest.raises(pytest.fail.Exception, match=f"SFPNET_REQUIRE_EXTRAS=1 but {MISSING} does not import"):
        conftest.importorskip_extra(MISSING, reason="needs the x extra")


def test_present_module_is_returned(monkeypatch):
    for required in (False, True):
        monkeypatch.setattr(conftest, "REQUIRE_EXTRAS", required)
        assert conftest.importorskip_extra("json", reason="-").__name__ == "json"
