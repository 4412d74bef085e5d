"""bench_speed's report of the machine it ran on."""

from underground_ros.cli.bench_speed import machine_description

_CPUINFO = """processor\t: 0
model name\t: AMD EPYC 9B14
flags\t\t: fpu sse2 avx2 fma
processor\t: 1
model name\t: AMD EPYC 9B14
flags\t\t: fpu sse2 avx2 fma
"""


def test_the_machine_is_described_by_its_model_and_extensions(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(_CPUINFO)
    machine = machine_description(str(cpuinfo))
    assert machine["cpu_model"] == "AMD EPYC 9B14"
    assert machine["cpu_flags"] == {"avx2": True, "avx512f": False, "avx512_bf16": False, "amx_bf16": False}
    assert machine["cpus"] >= 1


def test_without_cpuinfo_only_the_count_is_given(tmp_path):
    assert set(machine_description(str(tmp_path / "missing"))) == {"cpus"}
