"""Zenoh settings: a value of the wrong type (a bool for an integer) fails at start naming the field."""

import pytest

from services.common.zenoh_settings import SettingsError, ZenohSettings


@pytest.mark.parametrize("value", [True, False, 2 ** 63])
def test_connect_timeout_ms_must_be_an_integer_zenoh_takes_not_a_bool(value):
    """True passed ``isinstance(int)`` and reached Zenoh as ``true``: a raw ZError at open, not naming the
    field (as did an integer beyond an i64)."""
    with pytest.raises(SettingsError, match=r"zenoh\.connect_timeout_ms"):
        ZenohSettings.from_dict({"connect_timeout_ms": value})
