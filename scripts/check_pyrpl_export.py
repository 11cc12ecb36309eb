"""Runs a `tune --export FILE.pyrpl.json` through PyRPL's own IirFilter and compares
the filter PyRPL builds with the board loader's rounded sections (`board --json`).

    pip download pyrpl==0.9.9.1 --no-deps -d /tmp/pyrpl && (cd /tmp/pyrpl && unzip -o -q pyrpl-*.whl)
    piezo-workbench tune --controller ppf --session S.json --export ppf.pyrpl.json
    piezo-workbench board --session S.json --loops 1000 --json > board.json
    python3 scripts/check_pyrpl_export.py ppf.pyrpl.json board.json S.json /tmp/pyrpl

Only PyRPL's iir_theory.py is loaded (it needs numpy, not the rest of PyRPL's client).
"""

import importlib.util
import json
import sys
import types

import numpy as np

export_path, board_path, session_path, wheel_dir = sys.argv[1:5]
# iir_theory imports one name from PyRPL's package: give it that alone.
for name in ("pyrpl", "pyrpl.hardware_modules", "pyrpl.hardware_modules.iir"):
    module = types.ModuleType(name)
    module.__path__ = []
    sys.modules[name] = module
errors = types.ModuleType("pyrpl.errors")
errors.ExpectedPyrplError = Exception
sys.modules["pyrpl.errors"] = errors
spec = importlib.util.spec_from_file_location(
    "pyrpl.hardware_modules.iir.iir_theory",
    f"{wheel_dir}/pyrpl/hardware_modules/iir/iir_theory.py",
)
iir_theory = importlib.util.module_from_spec(spec)
spec.loader.exec_module(iir_theory)

export = json.load(open(export_path))
board = json.load(open(board_path))
hardware = json.load(open(session_path))["hardware"]
units = hardware["sensor_um_per_v"] / hardware["amplifier_gain_v_per_v"]
for axis, loaded in zip("xy", board["axes"]):
    iir = export[axis]["iir"]
    fmt = loaded["format"]
    pyrpl = iir_theory.IirFilter(
        [complex(*v) for v in iir["zeros"]],
        [complex(*v) for v in iir["poles"]],
        iir["gain"],
        loops=iir["loops"],
        dt=8e-9,
        iirstages=fmt["stages"],
        totalbits=fmt["bits"],
        shiftbits=fmt["shift"],
        moduledelay=0,
    )
    dt = loaded["dt_s"]
    freqs = np.logspace(0, np.log10(0.45 / dt), 400)
    zinv = np.exp(-2j * np.pi * freqs * dt)

    def sections(rows):
        h = sum((s["b0"] + s["b1"] * zinv) / (1 + s["a1"] * zinv + s["a2"] * zinv**2) for s in rows)
        return h * loaded["damping_gain"] * units

    board_h = sections(loaded["quantised"])
    own_rounding = np.abs(sections(loaded["designed"]) - board_h) / np.abs(board_h)
    pyrpl_h = pyrpl.tf_rounded(frequencies=freqs)
    rel = np.abs(pyrpl_h - board_h) / np.abs(board_h)
    print(f"{axis}: PyRPL built {len(pyrpl.coefficients_rounded)} sections at loops {pyrpl.loops}")
    for f_max in (1e3, 2e4, freqs[-1]):
        inside = freqs <= f_max
        phase = np.degrees(np.abs(np.angle(pyrpl_h[inside] / board_h[inside]))).max()
        print(
            f"   up to {f_max:8.0f} Hz: max |H_pyrpl - H_board|/|H_board| = {rel[inside].max():.2e}, "
            f"phase {phase:.4f} deg (the loader's own rounding: {own_rounding[inside].max():.2e})"
        )
    print(f"   DC: PyRPL {abs(pyrpl_h[0]):.6f}, board {abs(board_h[0]):.6f}, export dc_gain {iir['dc_gain']:.6f}")
