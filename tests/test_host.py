"""XLA:CPU host setup: flags only before the backend starts, a user's own flags win."""
import os

import pytest

from hydrojax import host


@pytest.fixture(autouse=True)
def x86(monkeypatch):
    """These tests pin the x86 host's setup (the FMA cap), whatever machine runs them; the ARM
    host's is tested by name below."""
    import platform
    monkeypatch.setattr(platform, "machine", lambda: "x86_64")


def test_configure_host_does_not_touch_a_started_backend(monkeypatch):
    import jax
    jax.devices()
    monkeypatch.setenv("XLA_FLAGS", "")
    assert host.configure_host()["applied"] is False
    assert os.environ["XLA_FLAGS"] == ""


@pytest.mark.parametrize("knows", [True, False])
def test_configure_host_turns_off_ynnpack_fusions_only_where_xla_has_the_flag(monkeypatch, knows):
    monkeypatch.setattr(host, "_backend_started", lambda: False)
    monkeypatch.setattr(host, "xla_knows", lambda flag: knows)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3")
    flags = host.configure_host()["xla_flags"].split()
    assert flags[0] == "--xla_force_host_platform_device_count=3" and "--xla_cpu_max_isa=AVX" in flags
    assert ("--xla_cpu_experimental_ynn_fusion_type=" in flags) is knows
    # a user's own setting wins
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=+dot")
    assert host.configure_host()["xla_flags"].count("ynn_fusion_type") == 1


def test_configure_host_devices_and_fma(monkeypatch):
    monkeypatch.setattr(host, "_backend_started", lambda: False)
    monkeypatch.setattr(host, "xla_knows", lambda flag: False)
    monkeypatch.setenv("XLA_FLAGS", "")
    flags = host.configure_host(devices=5, allow_fma=True)["xla_flags"]
    assert flags == os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=5"  # no leading blank
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=SSE4_2")
    flags = host.configure_host(devices=1)["xla_flags"].split()
    assert flags.count("--xla_cpu_max_isa=SSE4_2") == 1 and not any("=AVX" in f for f in flags)


def test_xla_flag_lookup_in_the_installed_jaxlib():
    assert host.xla_knows("xla_force_host_platform_device_count")
    assert not host.xla_knows("xla_cpu_no_such_flag_" + "0" * 8)


@pytest.mark.parametrize("flags, expect", [
    ("--xla_cpu_max_isa=AVX --xla_cpu_experimental_ynn_fusion_type=", "cpu-no-fma-no-ynn"),
    ("--xla_cpu_max_isa=AVX", "cpu-no-fma"),
    ("--xla_cpu_max_isa=SSE4_2", "cpu-no-fma"),
    ("--xla_cpu_experimental_ynn_fusion_type=+dot", "cpu-fma"),
    ("", "cpu-fma"),
    # XLA applies the last of repeated flags; the resume digest must name what it ran
    ("--xla_cpu_max_isa=AVX512 --xla_cpu_max_isa=AVX", "cpu-no-fma"),
    ("--xla_cpu_max_isa=AVX --xla_cpu_max_isa=AVX2", "cpu-fma"),
    ("--xla_cpu_experimental_ynn_fusion_type= --xla_cpu_experimental_ynn_fusion_type=+dot", "cpu-fma"),
    # XLA upper-cases the max ISA (CpuFeatureFromString): 'avx' turns FMA off too
    ("--xla_cpu_max_isa=avx", "cpu-no-fma"), ("--xla_cpu_max_isa=sse4_2", "cpu-no-fma"),
    ("--xla_cpu_max_isa=avx2", "cpu-fma")])
def test_numerics_digest_names_fma_and_ynnpack(monkeypatch, flags, expect):
    import jax
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")  # the XLA:CPU names, whatever runs the tests
    monkeypatch.setenv("XLA_FLAGS", flags)
    assert host.numerics() == expect


def test_numerics_of_another_platform_is_its_name(monkeypatch):
    """On a GPU the XLA:CPU flags decide nothing: the digest names the platform."""
    import jax
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX --xla_cpu_experimental_ynn_fusion_type=")
    assert host.numerics() == "gpu"
    monkeypatch.setattr(jax, "default_backend", lambda: "tpu")
    assert host.numerics() == "tpu"
    # ... and, as FMA contraction on CPU, does not free the bits from the batch shape
    assert not host.shape_independent("gpu") and not host.shape_independent("cpu-fma-no-ynn")
    assert host.shape_independent("cpu-no-fma-no-ynn") and host.shape_independent(None)


@pytest.mark.parametrize("machine, switchable", [("x86_64", True), ("AMD64", True), ("i686", True),
                                                 ("arm64", False), ("aarch64", False), ("ppc64le", False)])
def test_fma_can_be_switched_off_on_x86_only(monkeypatch, machine, switchable):
    """Off x86 (ARM: Apple silicon, Graviton) XLA's ISA cap names no instruction set of the host
    and fused multiply-add is in the base set: configure_host leaves the cap out, numerics()
    says cpu-fma (so the resume digest records the device count) whatever XLA_FLAGS says."""
    import platform

    import jax
    monkeypatch.setattr(platform, "machine", lambda: machine)
    monkeypatch.setattr(host, "_backend_started", lambda: False)
    monkeypatch.setattr(host, "xla_knows", lambda flag: False)
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    assert host.fma_switchable() is switchable
    monkeypatch.setenv("XLA_FLAGS", "")
    flags = host.configure_host(devices=2)["xla_flags"].split()
    assert flags == ["--xla_force_host_platform_device_count=2"] + (["--xla_cpu_max_isa=AVX"] if switchable else [])
    assert host.numerics() == ("cpu-no-fma" if switchable else "cpu-fma")
    assert host.shape_independent(host.numerics()) is switchable
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX")  # a user's cap names no ISA of an ARM host
    assert host.numerics() == ("cpu-no-fma" if switchable else "cpu-fma")


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_device_count_must_be_a_whole_number_from_one(bad):
    with pytest.raises(ValueError, match="devices"):
        host.configure_host(devices=bad)
    if not isinstance(bad, bool) and float(bad).is_integer():
        import argparse
        with pytest.raises(argparse.ArgumentTypeError, match="whole number >= 1"):
            host.device_count(str(bad))
    assert host.device_count("2") == 2


def test_a_users_device_count_is_kept_and_never_repeated(monkeypatch):
    """XLA_FLAGS's own device count wins over devices= and the default: exactly one such flag."""
    monkeypatch.setattr(host, "_backend_started", lambda: False)
    monkeypatch.setattr(host, "xla_knows", lambda flag: False)
    for devices in (None, 5):
        monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3")
        flags = host.configure_host(devices=devices)["xla_flags"].split()
        assert [f for f in flags if "device_count" in f] == ["--xla_force_host_platform_device_count=3"]
        assert flags == ["--xla_force_host_platform_device_count=3", "--xla_cpu_max_isa=AVX"]


# ----------------------------------------------------------------------------- several hosts
@pytest.mark.parametrize("kw, needle", [
    (dict(coordinator="localhost:18476"), r"--coordinator needs --num-processes P and --process-id I"),
    (dict(coordinator="localhost:18476", num_processes=2), r"--coordinator needs --process-id I"),
    (dict(coordinator="localhost:18476", process_id=0), r"--coordinator needs --num-processes P"),
    (dict(coordinator="localhost:18476", num_processes=1, process_id=5), r"--process-id 5: expected 0 <= I < 1"),
    (dict(coordinator="localhost:18476", num_processes=2, process_id=-1), r"--process-id -1: expected 0 <= I"),
    (dict(coordinator="localhost:18476", num_processes=0, process_id=0), r"--num-processes 0: expected .* >= 1"),
    (dict(coordinator="localhost", num_processes=1, process_id=0), r"--coordinator 'localhost': expected HOST:PORT"),
    (dict(coordinator="h:0", num_processes=1, process_id=0), r"--coordinator 'h:0': .*PORT in \[1, 65535\]"),
    (dict(coordinator=":8476", num_processes=1, process_id=0), r"--coordinator ':8476'"),
    (dict(num_processes=2), r"--num-processes needs --coordinator HOST:PORT .* or --distributed"),
    (dict(process_id=1), r"--process-id needs --coordinator"),
    (dict(num_processes=2, process_id=1), r"--num-processes and --process-id needs --coordinator"),
    (dict(distributed=True, num_processes=2, process_id=2), r"--process-id 2: expected 0 <= I < 2"),
    (dict(distributed=True, num_processes=-3), r"--num-processes -3"),
])
def test_several_hosts_options_are_checked_before_jax_starts(kw, needle):
    from hydrojax import ConfigError
    with pytest.raises(ConfigError, match=needle):
        host.distributed_options(**kw)


def test_several_hosts_options_give_initializes_arguments():
    assert host.distributed_options() is None  # one process: jax.distributed is not started
    assert host.distributed_options(coordinator="host0:8476", num_processes=2, process_id=1) == dict(
        coordinator_address="host0:8476", num_processes=2, process_id=1)
    assert host.distributed_options(coordinator="[::1]:8476", num_processes=1, process_id=0)["coordinator_address"] \
        == "[::1]:8476"
    assert host.distributed_options(distributed=True) == {}  # auto-detected (SLURM, Open MPI, TPU pods)
    # with --distributed the given ones override what is detected
    assert host.distributed_options(distributed=True, num_processes=4) == dict(num_processes=4)


def test_a_failed_distributed_start_is_one_clean_error(monkeypatch):
    import jax
    seen = []

    def fail(**kw):
        seen.append(kw)
        raise ValueError("coordinator_address should be defined.\n  (second line)")

    monkeypatch.setattr(jax.distributed, "initialize", fail)
    before = jax.config.jax_cpu_collectives_implementation  # start_distributed sets gloo: restored below
    monkeypatch.setattr(jax.config, "update", lambda name, value: seen.append((name, value)))
    with pytest.raises(host.DistributedError) as err:
        host.start_distributed({})
    msg = str(err.value)
    assert "\n" not in msg and "coordinator_address should be defined" in msg and "(second line)" in msg
    assert "--coordinator HOST:PORT --num-processes P --process-id I" in msg
    # a finished process waits at exit for process 0 (still writing DIR) longer than JAX's 300 s
    assert seen == [("jax_cpu_collectives_implementation", "gloo"), {"shutdown_timeout_seconds": 86400}]
    with pytest.raises(host.DistributedError, match=r"coordinator_address='h:1', num_processes=2"):
        host.start_distributed(dict(coordinator_address="h:1", num_processes=2, process_id=0))
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: seen.append(kw))
    host.start_distributed(dict(coordinator_address="h:1", num_processes=1, process_id=0))
    assert seen[-1] == dict(coordinator_address="h:1", num_processes=1, process_id=0, shutdown_timeout_seconds=86400)
    host.start_distributed(dict(shutdown_timeout_seconds=5))  # a caller's own wins
    assert seen[-1] == dict(shutdown_timeout_seconds=5)
    monkeypatch.undo()
    assert jax.config.jax_cpu_collectives_implementation == before


# --- coordinator, counts, numerics names and failed starts (pinned by a mutation audit)
def test_coordinator_port_bounds_and_host_are_checked_exactly():
    """PORT 65535 is the largest accepted (65536 refused); a blank HOST is refused."""
    from hydrojax import ConfigError
    assert host.distributed_options(coordinator="h:65535", num_processes=1, process_id=0)["coordinator_address"] \
        == "h:65535"
    assert host.distributed_options(coordinator="h:1", num_processes=1, process_id=0)["coordinator_address"] == "h:1"
    for bad in ("h:65536", " :8476", "h:", "h:84x6", "h: 8476", "h:8476 "):
        with pytest.raises(ConfigError, match=r"--coordinator .*expected HOST:PORT"):
            host.distributed_options(coordinator=bad, num_processes=1, process_id=0)


@pytest.mark.parametrize("kw", [dict(num_processes=True), dict(process_id=False), dict(num_processes=2.0),
                                dict(distributed=True, process_id=True)])
def test_several_hosts_counts_must_be_whole_numbers_not_booleans(kw):
    from hydrojax import ConfigError
    with pytest.raises(ConfigError, match=r"expected a whole number"):
        host.distributed_options(**{"coordinator": "h:1", **kw})


def test_fma_allowed_names():
    assert host.fma_allowed("cpu-fma") and host.fma_allowed("cpu-fma-no-ynn")
    assert not host.fma_allowed("cpu-no-fma") and not host.fma_allowed("cpu-no-fma-no-ynn")
    assert not host.fma_allowed(None) and not host.fma_allowed("gpu")


def test_a_failed_distributed_start_hints_at_the_options_unless_a_coordinator_was_given(monkeypatch):
    """The hint is there whenever no coordinator was given (settings passed but not its address),
    and a very long message from JAX is cut to 400 characters."""
    import jax

    def fail(**kw):
        raise RuntimeError("x" * 1000)

    monkeypatch.setattr(jax.distributed, "initialize", fail)
    monkeypatch.setattr(jax.config, "update", lambda name, value: None)
    with pytest.raises(host.DistributedError) as err:
        host.start_distributed(dict(num_processes=2, process_id=1))
    msg = str(err.value)
    assert msg.startswith("jax.distributed.initialize(num_processes=2, process_id=1) failed: ")
    assert ": " + "x" * 400 + " ...; off a SLURM or Open MPI job or a TPU pod give --coordinator HOST:PORT" in msg
    assert "x" * 401 not in msg
    with pytest.raises(host.DistributedError) as err:
        host.start_distributed(dict(coordinator_address="h:1", num_processes=2, process_id=1))
    assert str(err.value).endswith("x" * 400 + " ...")


@pytest.mark.parametrize("text", ["abc", "1.5", "", "two"])
def test_device_count_refuses_text_that_is_not_a_number(text):
    import argparse
    with pytest.raises(argparse.ArgumentTypeError, match="whole number >= 1"):
        host.device_count(text)


def test_an_unknown_backend_state_counts_as_started_once_jax_is_imported(monkeypatch):
    """Should jax move its private xla_bridge, configure_host assumes the worst (the backend may
    have started: flags would be ignored) rather than reporting flags as applied."""
    import sys

    import jax._src
    monkeypatch.delattr(jax._src, "xla_bridge")
    monkeypatch.setitem(sys.modules, "jax._src.xla_bridge", None)  # the import now fails
    assert host._backend_started() is True
    monkeypatch.setenv("XLA_FLAGS", "")
    assert host.configure_host() == {"xla_flags": "", "applied": False}


# --- the default device count, empty and 400-character messages, the processes' range
def test_the_default_device_count_is_one_per_core(monkeypatch):
    """devices=None gives os.cpu_count() host devices (1 where the count is unknown)."""
    monkeypatch.setattr(host, "_backend_started", lambda: False)
    monkeypatch.setattr(host, "xla_knows", lambda flag: False)
    for cores, want in ((7, 7), (None, 1)):
        monkeypatch.setattr(os, "cpu_count", lambda: cores)
        monkeypatch.setenv("XLA_FLAGS", "")
        flags = host.configure_host(allow_fma=True)["xla_flags"].split()
        assert flags == [f"--xla_force_host_platform_device_count={want}"]


def test_a_failed_start_without_a_message_names_the_exception_and_one_of_400_is_kept_whole(monkeypatch):
    import jax
    monkeypatch.setattr(jax.config, "update", lambda name, value: None)
    for exc, want in ((RuntimeError(), "RuntimeError"), (RuntimeError("..."), "RuntimeError"),
                      (ValueError("y" * 400), "y" * 400), (ValueError("no coordinator."), "no coordinator")):
        def fail(**kw):
            raise exc

        monkeypatch.setattr(jax.distributed, "initialize", fail)
        with pytest.raises(host.DistributedError) as err:
            host.start_distributed(dict(coordinator_address="h:1", num_processes=1, process_id=0))
        assert str(err.value) == ("jax.distributed.initialize(coordinator_address='h:1', num_processes=1, "
                                  f"process_id=0) failed: {want}")


def test_a_process_id_past_the_count_names_the_processes_range():
    from hydrojax import ConfigError
    with pytest.raises(ConfigError, match=r"^--process-id 3: expected 0 <= I < 3 \(--num-processes 3: processes "
                                          r"0 to 2\)$"):
        host.distributed_options(coordinator="h:1", num_processes=3, process_id=3)


def test_process_0s_index_and_an_auto_detected_count_reach_initialize():
    """process_id=0 (process 0, which writes DIR) is an argument of its own, not a missing one."""
    assert host.distributed_options(coordinator="h:1", num_processes=2, process_id=0) == dict(
        coordinator_address="h:1", num_processes=2, process_id=0)
    assert host.distributed_options(distributed=True, process_id=0) == dict(process_id=0)
