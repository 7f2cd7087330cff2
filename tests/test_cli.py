import subprocess
import sys

from miretr_fast.cli import main


def test_info_prints_versions_and_cache(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert "torch" in out and "warp" in out and "kernel cache" in out


def test_info_warmup_precompiles_every_kernel_module(capsys):
    from miretr_fast.bindings import runtime

    assert main(["info", "--warmup"]) == 0
    out = capsys.readouterr().out
    assert f"precompiled {len(runtime.kernel_modules())} kernel modules for cpu" in out


def test_bench_quick_runs_one_op(capsys):
    assert main(["bench", "--quick", "--device", "cpu", "--op", "grid_subsample"]) == 0
    out = capsys.readouterr().out
    assert "grid_subsample" in out and "x" in out


def test_console_script_entry_point():
    out = subprocess.run([sys.executable, "-m", "miretr_fast.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "info" in out.stdout and "bench" in out.stdout
