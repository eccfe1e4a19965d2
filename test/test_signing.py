"""HMAC-signed weights (morl_interfaces.signing) and ``reconfigure --key-file`` over DDS."""
from __future__ import annotations

import os
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from morl_interfaces.signing import MIN_KEY_BYTES, KeyFileError, SignatureError, WeightsVerifier, load_key, sign_weights
from morl_interfaces.topics import SIGNATURE_FIELDS, WEIGHTS

KEY = b"0123456789abcdef0123456789abcdef"
NOW_S = 1_800_000_000.0


def verifier(clock_s: float = NOW_S, **kwargs) -> WeightsVerifier:
    return WeightsVerifier(KEY, clock=lambda: clock_s, **kwargs)


def signed(w=(3.0, 7.0), sequence=1, stamp_s=NOW_S, key=KEY):
    return sign_weights(key, w[0], w[1], sequence=sequence, stamp_ms=int(stamp_s * 1000))


def key_file(tmp_path, content: bytes = KEY + b"\n", mode: int = 0o600):
    path = tmp_path / "weights.key"
    path.write_bytes(content)
    path.chmod(mode)
    return path


def test_a_signed_message_has_every_weights_field_and_passes_the_topic_check():
    values = signed()
    assert list(values) == [*WEIGHTS.fields, *SIGNATURE_FIELDS]
    labels, data = list(values), [float(v) for v in values.values()]
    assert WEIGHTS.decode(labels, data) == values  # integers survive the float64 transport exactly
    assert all(0 <= values[f"mac_{i}"] < 2**32 for i in range(8))


def test_the_mac_is_hmac_sha256_over_big_endian_doubles_and_counters():
    import hashlib
    import hmac

    values = signed(w=(2.5, 1e-3), sequence=42, stamp_s=NOW_S)
    payload = struct.pack(">ddQQ", 2.5, 1e-3, 42, int(NOW_S * 1000))
    digest = hmac.new(KEY, payload, hashlib.sha256).digest()
    assert [values[f"mac_{i}"] for i in range(8)] == list(struct.unpack(">8I", digest))


def test_verifier_accepts_fresh_authentic_messages_in_sequence_order():
    check = verifier()
    assert check.verify(signed(sequence=5)) == (3.0, 7.0)
    assert check.verify(signed(w=(1.0, 9.0), sequence=6, stamp_s=NOW_S - 29)) == (1.0, 9.0)
    assert check.last_sequence == 6


@pytest.mark.parametrize("values, reason", [
    ({"w_infeed": 3.0, "w_thickness": 7.0}, "unsigned"),
    ({**signed(), "w_thickness": 8.0}, "bad MAC"),
    (signed(key=b"another key of sixteen bytes"), "bad MAC"),
    ({**signed(), "mac_3": 2.0**32}, "bad MAC"),
    (signed(stamp_s=NOW_S - 31), "too old"),
    (signed(stamp_s=NOW_S + 31), "from the future"),
    ({k: v for k, v in signed().items() if k != "mac_7"}, "incomplete signature"),
])
def test_verifier_names_the_reason_of_a_rejection(values, reason):
    with pytest.raises(SignatureError, match=reason):
        verifier().verify(values)


def test_a_replayed_or_older_sequence_is_rejected():
    check = verifier()
    message = signed(sequence=10)
    check.verify(message)
    with pytest.raises(SignatureError, match="replayed: sequence 10 is not above the last accepted 10"):
        check.verify(message)
    with pytest.raises(SignatureError, match="replayed"):
        check.verify(signed(sequence=9))
    with pytest.raises(SignatureError, match="bad MAC"):  # a rejected message moves nothing
        check.verify({**signed(sequence=11), "w_infeed": 1.0})
    assert check.verify(signed(sequence=11)) == (3.0, 7.0)


@settings(max_examples=50, deadline=None)
@given(st.sampled_from(list(SIGNATURE_FIELDS) + list(WEIGHTS.fields)), st.integers(1, 2**31))
def test_any_change_to_any_signed_field_is_detected(field, delta):
    values = signed(sequence=100)
    values[field] = values[field] + delta
    with pytest.raises(SignatureError):
        verifier().verify(values)


def test_load_key_refuses_unusable_files_with_one_line(tmp_path):
    assert load_key(key_file(tmp_path)) == KEY  # surrounding whitespace is not part of the key
    cases = [(b"", 0o600, "is empty"), (b"short\n", 0o600, f"fewer than {MIN_KEY_BYTES}"),
             (KEY, 0o644, "accessible to every user"), (KEY, 0o602, "accessible to every user")]
    for content, mode, message in cases:
        with pytest.raises(KeyFileError, match=message) as error:
            load_key(key_file(tmp_path, content, mode))
        assert "\n" not in str(error.value)
    with pytest.raises(KeyFileError, match="cannot read it"):
        load_key(tmp_path / "missing.key")
    if os.geteuid() != 0:  # root reads any file
        with pytest.raises(KeyFileError, match="cannot read it"):
            load_key(key_file(tmp_path, KEY, 0o000))


def test_reconfigure_signs_with_a_growing_sequence(ros_node, spawn, tmp_path):
    from std_msgs.msg import Float64MultiArray

    from morl_interfaces.ros_io import from_msg, qos_for

    from conftest import python_module_command

    received = []
    ros_node.create_subscription(Float64MultiArray, WEIGHTS.name, lambda m: received.append(from_msg(WEIGHTS, m)),
                                 qos_for(WEIGHTS))
    path = key_file(tmp_path)
    check = WeightsVerifier(load_key(path))
    for w_infeed in (2.0, 4.0):
        proc = spawn(f"reconfigure{w_infeed:g}", python_module_command(
            "morl_control.ros.reconfigure", "--w-infeed", str(w_infeed), "--w-thickness", "6", "--no-wait",
            "--key-file", str(path)))
        assert proc.wait(30) == 0, proc.output()
        count = int(w_infeed / 2)
        assert ros_node.spin_until(lambda count=count: len(received) == count, 20), proc.output()
        assert check.verify(received[-1]) == (w_infeed, 6.0)
        assert "signed (sequence" in proc.output()
    with pytest.raises(SignatureError, match="replayed"):
        check.verify(received[0])


def test_reconfigure_with_an_unusable_key_file_exits_2_with_one_line(spawn, tmp_path):
    from conftest import python_module_command

    path = key_file(tmp_path, KEY, 0o644)
    proc = spawn("reconfigure", python_module_command(
        "morl_control.ros.reconfigure", "--w-infeed", "2", "--w-thickness", "6", "--key-file", str(path)))
    assert proc.wait(30) == 2
    expected = f"reconfigure: key file {path} is accessible to every user (mode 644); chmod 600 {path}"
    assert proc.output().strip() == expected
