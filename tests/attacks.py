"""`make attacks`: every security hole of issue 11 tried again, and the table of what each
met (attack, expected, observed), written to build/attacks.md.

    python -m tests.attacks [-k EXPR]

Each row is a pytest test (most in tests/test_attacks.py); a row's observed text is what
the test recorded (build/attacks/<id>.txt), else what its outcome says.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OBSERVED = ROOT / "build" / "attacks"
A = "tests/test_attacks.py::"
R = "tests/test_review11.py::"

# (id, attack, expected, test)
ATTACKS = [
    ("package-forged", "flip open_index in manifest.json on the flash (no key)",
     "refused at boot, button only, logged",
     A + "test_a_package_changed_without_the_key_does_not_run"),
    ("package-unlisted-source", "model.py beside the checked model file",
     "never imported; package refused, logged", A + "test_source_beside_the_model_never_runs"),
    ("package-path-escape", "a manifest listing ../secret.bin, installed from the host",
     "host refuses before copying; device refuses too",
     A + "test_a_package_naming_a_path_outside_its_folder_is_refused"),
    ("package-rollback", "install, or plant, an older genuine package",
     "refused by host and device, logged", A + "test_an_older_package_is_refused"),
    ("evaluate-foreign-code", "`orthosis evaluate` on someone else's m2cgen package",
     "exit 4, its model.py never runs", A + "test_evaluate_never_runs_code_it_did_not_build"),
    ("repl", "ask for the REPL (mpremote) on a shipping device",
     "refused unless powered on with the button held",
     "tests/test_link_hil.py::test_the_repl_is_handed_over_only_in_maintenance"),
    ("replay-after-reprovision", "replay a recorded 900-permille TENDON after provisioning "
     "the same key again", "bad MAC (new nonce), tendon stays, logged",
     A + "test_a_replay_after_provisioning_the_same_key_again_is_refused"),
    ("counter-exhaustion", "a genuine message at counter 2**32-1",
     "no lockout: the next HELLO renews the nonce, logged",
     A + "test_a_counter_at_its_last_value_does_not_lock_the_host_out"),
    ("ble-stranger", "bond over BLE (just works) and read telemetry, config, log",
     "nothing but HELLO until the key is proved",
     "tests/test_link_hil.py::test_ble_link_needs_bonding_and_authentication"),
    ("auth-flood", "3000 forged messages and 200 radio connections, then PROVISION",
     "counted and rate-limited in security.log, logs bounded, PROVISION saved",
     A + "test_a_flood_of_forgeries_is_logged_bounded_and_provisioning_still_saves"),
    ("secret-write-fails", "the flash refuses secret.bin during provisioning",
     "the old key stays in use (no lockout), nothing half written",
     "tests/test_core_cases.py::test_cpython[safety_cases-test_provision_failing_to_write_keeps_the_old_key]"),
    ("first-secret-needs-presence", "provision a device that has no secret, not in maintenance",
     "refused; a new secret needs the current one",
     "tests/test_core_cases.py::test_cpython[safety_cases-test_first_secret_needs_maintenance_and_a_new_secret_a_new_nonce]"),
    ("parser-huge-int", "a 30-digit integer in an EMG cell", "exit 3 with file and line",
     "tests/test_cli_inputs.py::test_a_huge_integer_in_an_emg_cell_is_malformed_input"),
    ("parser-not-utf8", "a gesture or ROAM file that is not UTF-8", "exit 3 with file and line",
     "tests/test_cli_inputs.py::test_text_that_is_not_utf8_is_malformed_input"),
    ("parser-fifo", "a FIFO as the input file", "exit 3 at once, no hang",
     "tests/test_cli_inputs.py::test_a_pipe_as_input_is_refused_without_blocking"),
    ("output-over-input", "--out X --force where X is, or holds, the input",
     "exit 5, the input untouched",
     "tests/test_cli_inputs.py::test_an_output_that_is_or_holds_the_input_is_refused"),
    ("forest-header", "a forest.bin header claiming 1e9 nodes", "refused before allocating",
     "tests/test_core_cases.py::test_cpython[forest_cases-test_corrupt_files_refused]"),
    ("fuzz-mac-disabled", "the link fuzzer with the MAC check, replay guard or BLE gate "
     "removed from the firmware", "the fuzzer fails",
     "tests/test_fuzz.py::test_link_fuzz_finds_a_disabled_check"),
    ("fuzz-package-disabled", "the package fuzzer with the signature, rollback or "
     "unlisted-file check removed", "the fuzzer fails",
     "tests/test_fuzz.py::test_package_fuzz_finds_a_disabled_check"),
    # the second red team's (REVIEW11.md)
    ("flash-code", "board.py, core/, boot.py, main.py written to the flash",
     "never run: the frozen firmware only", R + "test_r11_1_a_board_py_on_the_flash_never_runs"),
    ("host-signs-foreign", "make flash PACKAGE= with a stranger's model.mpy",
     "refused: the host signs only what it built", R +
     "test_r11_2_the_host_never_signs_code_it_did_not_build"),
    ("other-device", "patient A's package copied to patient B's device",
     "refused: the signed manifest names A", R +
     "test_r11_3_a_package_signed_for_one_device_is_refused_by_another"),
    ("maintenance-repl", "button held at power-on, then ask for the REPL without the key",
     "refused on a provisioned device", R +
     "test_r11_4_maintenance_on_a_provisioned_device_needs_the_key"),
    ("ble-provision", "a signed PROVISION over BLE", "refused before the MAC check",
     R + "test_r11_5_no_provisioning_over_ble"),
    ("ble-info", "a bonded stranger's HELLO", "id, nonce, provisioned only",
     R + "test_r11_6_a_bonded_stranger_learns_nothing_about_the_wearer"),
    ("package-symlink", "a package file that is a link to a host file",
     "refused, nothing copied", R + "test_r11_7_a_symlink_in_a_package_never_copies_a_host_file"),
    ("package-fifo", "a FIFO as manifest.json", "refused at once",
     R + "test_r11_8_a_package_of_special_files_is_refused_at_once"),
    ("evaluate-pyc", "a planted __pycache__ .pyc beside a sealed model.py",
     "never runs: the checked bytes are compiled", R +
     "test_r11_9_evaluate_runs_only_the_code_it_checked"),
    ("escape-main", "an exception escaping main.py at every boot",
     "board reset, motor off, never the REPL",
     R + "test_r11_10_an_exception_escaping_main_py_resets_the_board"),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.attacks", description=__doc__.split("\n")[0])
    ap.add_argument("-k", help="only the attacks whose id contains this")
    args = ap.parse_args(argv)
    rows = [r for r in ATTACKS if not args.k or args.k in r[0]]
    shutil.rmtree(OBSERVED, ignore_errors=True)
    results: dict[str, str] = {}
    for aid, _, _, test in rows:
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                               test], cwd=ROOT, capture_output=True, text=True)
        results[aid] = "held" if proc.returncode == 0 else "FAILED"
        print(f"{results[aid]:6}  {aid}", flush=True)
        if proc.returncode:
            print(proc.stdout[-3000:])
    lines = ["| attack | expected | observed |", "|---|---|---|"]
    for aid, attack, expected, test in rows:
        note = OBSERVED / f"{aid}.txt"
        seen = note.read_text().strip() if note.exists() else f"as expected ({test})"
        if results[aid] != "held":
            seen = f"**FAILED** ({test})"
        lines.append(f"| {attack} | {expected} | {seen.replace('|', '/')} |")
    table = "\n".join(lines) + "\n"
    out = ROOT / "build" / "attacks.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(table)
    print(table)
    print(f"written to {out}")
    return 0 if all(v == "held" for v in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
