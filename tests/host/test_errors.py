"""A full disk is named as such, from the real error the kernel gives (/dev/full), also when it
is the cause of another error; anything else is not taken for one."""

from __future__ import annotations

import pytest

from hostd.errors import disk_full, shown


def _enospc() -> OSError:
    with pytest.raises(OSError) as err:
        with open("/dev/full", "wb", buffering=0) as f:
            f.write(b"frame")
    return err.value


def test_a_write_to_a_full_disk_is_named_disk_full():
    message = disk_full(_enospc())
    assert message is not None and message.startswith("disk full")
    assert "No space left on device" in message and "resume the job" in message
    try:
        try:
            raise _enospc()
        except OSError as exc:
            raise RuntimeError("writing frame 3 failed") from exc
    except RuntimeError as wrapped:
        assert disk_full(wrapped) == message
    assert disk_full(PermissionError(13, "Permission denied")) is None
    assert disk_full(ValueError("x")) is None


def test_a_huge_value_is_quoted_cut_short():
    assert shown("abc") == "'abc'"
    text = shown("n" * 10_000_000)
    assert len(text) < 80 and text.endswith("(10000002 characters)")
