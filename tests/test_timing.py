"""Timing side by side on a shared host: interleaved invocations, the CPU named, the latency benchmark's ratios."""

import os
import sys

import numpy as np
import pytest

from banet_tf.runtime.litert import cpu_description, interleaved_times_ms

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))


def test_the_calls_run_in_turn_in_order_and_in_reverse_after_their_warm_up():
    order = []
    calls = [lambda c=c: order.append(c) for c in "abc"]
    times = interleaved_times_ms(calls, rounds=3, warmup=2)
    assert "".join(order) == "aabbcc" + "abc" + "cba" + "abc"
    assert [len(t) for t in times] == [3, 3, 3] and all(ms >= 0 for t in times for ms in t)
    with pytest.raises(ValueError, match="rounds=0"):
        interleaved_times_ms(calls, rounds=0)


@pytest.mark.parametrize(("lines", "name", "dot"), [
    (["model name\t: Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz", "flags\t\t: fpu avx2 avx512f avx512_vnni"],
     "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz", "avx512_vnni"),
    (["model name\t: AMD EPYC 7B12", "flags\t\t: fpu sse4_2 avx2 fma"], "AMD EPYC 7B12", None),
    (["processor\t: 0", "Features\t: fp asimd crc32 atomics asimddp"], None, "asimddp"),
])
def test_the_cpu_is_named_with_whether_int8_has_dot_products(tmp_path, lines, name, dot):
    path = tmp_path / "cpuinfo"
    path.write_text("\n".join(lines + ["", *lines]) + "\n")  # two processors, the same
    cpu = cpu_description(str(path))
    assert cpu["int8_dot_product"] == dot and cpu["cpus"] == os.cpu_count()
    if name:
        assert cpu["name"] == name
    else:  # Arm's cpuinfo has no model name: the platform's
        assert cpu["name"]
    assert cpu_description(str(tmp_path / "absent"))["int8_dot_product"] is None


def test_the_latency_benchmark_reads_its_goals_from_the_ratios_within_each_round():
    import latency

    # Vanilla's int8 medians moved; each round's ratio held at 2.5x for full. Full has 2.2x vanilla's MACs.
    def row(variant, macs):
        return {"variant": variant, "macs": macs, "float32": {"median_ms": 40.0}, "int8": {"median_ms": 10.0}}

    rows = [row("vanilla", 10), row("full", 22)]
    # Its float32 took 3x vanilla float32's time in each round: 73 % of vanilla's float32 MAC throughput.
    rows[0].update(int8_over_float32=0.5, int8_time_vs_vanilla=1.0, float32_time_vs_vanilla=1.0)
    rows[1].update(int8_over_float32=0.45, int8_time_vs_vanilla=2.5, float32_time_vs_vanilla=3.0)
    markdown = latency.table(rows)
    assert rows[1]["int8_throughput_vs_vanilla"] == pytest.approx(2.2 / 2.5)
    assert rows[1]["float32_throughput_vs_vanilla"] == pytest.approx(2.2 / 3.0, abs=1e-3)
    assert "| full | 0.00 | 40.0 | 10.0 | 0.45 | 2.50x | 88% | 73% | 2.20x |" in markdown
    # Without int8 dot products float32's throughput stands in; with them, int8 at <= 0.5x float32 counts.
    met = latency.goals(rows, "mobilenet_v2", None)
    assert met["int8_throughput_vs_vanilla >= 0.8"] == {"vanilla": True, "full": True}
    assert met["float32_throughput_vs_vanilla >= 0.8 (no int8 dot products: the stand-in)"] == {
        "vanilla": True, "full": False}
    assert met["int8_over_float32 <= vanilla's (0.50)"] == {"vanilla": True, "full": True}
    assert not any(goal.startswith("int8_over_float32 <= 0.5") for goal in met)
    met = latency.goals(rows, "mobilenet_v2", "avx512_vnni")
    assert met["int8_over_float32 <= 0.5"] == {"vanilla": True, "full": True}
    assert not any(goal.startswith("float32_throughput") for goal in met)
    rows[1]["int8_time_vs_vanilla"] = 2.9  # 76 %
    latency.table(rows)
    met = latency.goals(rows, "densenet121", "avx512_vnni")
    assert met["int8_throughput_vs_vanilla >= 0.8"]["full"] is False
    assert met["int8_time_vs_vanilla <= 1.25 (full)"] == {"full": False}
    assert np.isclose(rows[1]["int8_throughput_vs_vanilla"], 0.759)
