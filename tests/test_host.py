"""speed.host: the record of the host a benchmark ran on, and its one-line description."""

from speed.host import cpu_record, describe


def test_host_record_reads_cpuinfo_and_caches(tmp_path):
    """The host of a figure: model, cores, the ISA flags that decide the fast kernels, caches."""
    flags = "fpu sse avx2 fma avx512f avx512_bf16 amx_tile"
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("".join(f"processor\t: {i}\nmodel name\t: Probe Xeon\nphysical id\t: 0\ncore id\t: {i // 2}\n"
                               f"flags\t\t: {flags}\n\n" for i in range(4)))
    for index, (level, kind, size, shared) in enumerate([(1, "Data", "48K", "0,2"), (1, "Instruction", "32K", "0,2"),
                                                         (2, "Unified", "2048K", "0,2"), (3, "Unified", "105M", "0-3")]):
        folder = tmp_path / "cpu" / "cpu0" / "cache" / f"index{index}"
        folder.mkdir(parents=True)
        for name, value in (("level", level), ("type", kind), ("size", size), ("shared_cpu_list", shared)):
            (folder / name).write_text(f"{value}\n")
    record = cpu_record(cpuinfo, tmp_path / "cpu")
    assert record["model"] == "Probe Xeon" and record["logical_cpus"] == 4 and record["physical_cores"] == 2
    assert record["isa"] == {"avx2": True, "fma": True, "avx512f": True, "avx512_vnni": False, "avx512_bf16": True,
                             "amx_tile": True, "amx_bf16": False}
    assert [(c["level"], c["type"], c["size_bytes"], c["shared_by"]) for c in record["caches"]] == [
        (1, "Data", 48 * 2**10, 2), (1, "Instruction", 32 * 2**10, 2), (2, "Unified", 2 * 2**20, 2),
        (3, "Unified", 105 * 2**20, 4)]
    line = describe(record, {"XLA": {"float32": 0.22}, "torch": {"float32": 1.66, "bfloat16": 0.0003}})
    assert line.startswith("host: Probe Xeon, ") and "usable CPUs of 4 (2 cores)" in line
    assert "avx2 fma avx512f avx512_bf16 amx_tile, no avx512_vnni amx_bf16" in line
    assert "L1d 48 KiB (shared by 2), L2 2 MiB (shared by 2), L3 105 MiB (shared by 4)" in line
    assert line.endswith("; float32 matmul: XLA 220, torch 1660 GFLOP/s; bfloat16 matmul: torch 0.3 GFLOP/s")
    gpu = describe(record, {"XLA (default precision)": {"float32": 48.3}, "torch": {"float32": 51.2}}, "NVIDIA H100")
    assert gpu.endswith("; device NVIDIA H100: float32 matmul: XLA (default precision) 48, torch 51 TFLOP/s")
    bare = cpu_record(tmp_path / "missing", tmp_path / "none")  # not Linux: what platform says, flags unknown
    assert bare["isa"] == {} and bare["caches"] == [] and "ISA flags unknown" in describe(bare)
    (tmp_path / "cpu" / "cpu0" / "cache" / "index3" / "shared_cpu_list").write_text("\n")  # an odd sysfs file
    assert len(cpu_record(cpuinfo, tmp_path / "cpu")["caches"]) == 3  # that cache is left out, nothing raises
