"""An independent EtherCAT master against the drive emulator: SOEM through pysoem.

Usage: soem_master.py IFNAME EMULATOR_PID

Runs, on the master end of the veth pair that tests/soem.rs made: config_init and the identity;
SDO reads and writes (with the aborts a master meets); SDO information (the object dictionary
as SOEM reads it); the FoE request a master may try (a mailbox error); config_map with its
sizes; INIT -> PRE-OP -> SAFE-OP -> OP; the CiA 402 sequence to "operation enabled"; 2000
cycles of process data with a constant torque; a drive fault (SIGRTMIN+1 to the emulator) and
its reset. Prints one JSON line of what it found (every step's outcome, never an assertion:
tests/soem.rs asserts); a step that raised is recorded under "errors" and the run goes on where
it can.
"""

import json
import os
import signal
import struct
import sys
import time

import pysoem

CST = 10
TORQUE_PERMILLE = 300
CYCLES = 2000
PERIOD_S = 0.001


def main():
    ifname, emulator_pid = sys.argv[1], int(sys.argv[2])
    out = {"pysoem": pysoem.__version__, "errors": []}

    def step(name, f):
        try:
            return f()
        except Exception as e:  # recorded for the Rust test, which asserts
            out["errors"].append(f"{name}: {type(e).__name__}: {e}")
            return None

    master = pysoem.Master()
    master.open(ifname)
    try:
        run(master, emulator_pid, out, step)
    finally:
        master.close()
    print(json.dumps(out), flush=True)


def u(b, fmt):
    return struct.unpack(fmt, b)[0]


def run(master, emulator_pid, out, step):
    out["slaves"] = master.config_init()
    if out["slaves"] < 1:
        return
    s = master.slaves[0]
    out["identity"] = {"vendor": s.man, "product": s.id, "revision": s.rev, "name": s.name}
    out["state_after_init"] = s.state

    # SDO reads and writes, and the aborts of bad requests.
    out["device_type"] = step("0x1000", lambda: u(s.sdo_read(0x1000, 0), "<I"))
    out["vendor_sdo"] = step("0x1018:01", lambda: u(s.sdo_read(0x1018, 1), "<I"))
    out["device_name"] = step("0x1008", lambda: s.sdo_read(0x1008, 0).decode())
    out["sm_types"] = step("0x1C00", lambda: [s.sdo_read(0x1C00, i)[0] for i in range(5)])
    step("0x6060 = CST", lambda: s.sdo_write(0x6060, 0, bytes([CST])))
    out["mode_display_sdo"] = step("0x6061", lambda: u(s.sdo_read(0x6061, 0), "<b"))
    step("0x6072 = 1000", lambda: s.sdo_write(0x6072, 0, struct.pack("<H", 1000)))
    out["max_torque"] = step("0x6072", lambda: u(s.sdo_read(0x6072, 0), "<H"))
    out["aborts"] = {}
    for name, f in [
        ("csp", lambda: s.sdo_write(0x6060, 0, bytes([8]))),
        ("read_only", lambda: s.sdo_write(0x6041, 0, struct.pack("<H", 0))),
        ("no_object", lambda: s.sdo_read(0x1234, 0)),
        ("no_subindex", lambda: s.sdo_read(0x1018, 9)),
        ("complete_access", lambda: s.sdo_read(0x1018, 0, ca=True)),
    ]:
        try:
            f()
            out["aborts"][name] = None
        except pysoem.SdoError as e:
            out["aborts"][name] = e.abort_code
    # SDO information: the object dictionary as SOEM reads it (OD list, descriptions).
    od = step("SDO information", lambda: s.od)
    if od is not None:
        out["od"] = {f"{o.index:#06x}": o.name.decode(errors="replace") for o in od}
    # FoE, which the drive does not speak: a mailbox error reply (code 2, unsupported protocol).
    t0 = time.monotonic()
    try:
        s.foe_read("firmware", 0, 64, 300_000)
        out["foe"] = "no error"
    except pysoem.MailboxError as e:
        out["foe"] = {"mailbox_error": e.error_code}
    except Exception as e:
        out["foe"] = f"{type(e).__name__}: {e}"
    out["foe_s"] = time.monotonic() - t0

    # Process data: SOEM maps from 0x1C00 and the CoE PDO assignment.
    out["iomap"] = master.config_map()
    out["outputs"], out["inputs"] = len(s.output), len(s.input)
    out["expected_wkc"] = master.expected_wkc
    out["safeop"] = master.state_check(pysoem.SAFEOP_STATE, 2_000_000)
    wkcs = []
    clock = {"next": time.monotonic()}

    def cycle(controlword, torque=0):
        # One frame per period, as a master cycles (the drive's time is the ESC's clock: its
        # state machine and joint advance per period, not per frame).
        clock["next"] = max(clock["next"] + PERIOD_S, time.monotonic())  # no burst after a pause
        time.sleep(max(0.0, clock["next"] - time.monotonic()))
        s.output = struct.pack("<Hbh", controlword, CST, torque)
        master.send_processdata()
        wkcs.append(master.receive_processdata(20_000))  # µs: a generous wait, not a timing check
        i = bytes(s.input)
        sw, mode, pos, vel, tq = struct.unpack("<Hbiih", i[:13])
        return sw, mode, pos, vel, tq

    for _ in range(20):
        cycle(0)
    master.state = pysoem.OP_STATE
    master.write_state()
    for _ in range(200):
        cycle(0)
        if master.state_check(pysoem.OP_STATE, 1000) == pysoem.OP_STATE:
            break
    master.read_state()
    out["op"] = s.state

    # CiA 402: shutdown, switch on, enable operation.
    states = []
    for cw in (0x06, 0x07, 0x0F):
        for _ in range(20):
            sw, *_ = cycle(cw)
        states.append(sw)
    out["statuswords"] = states
    out["mode_display"] = cycle(0x0F)[1]

    # 2000 cycles with a constant torque: the joint moves.
    wkcs.clear()
    first = cycle(0x0F, TORQUE_PERMILLE)
    for _ in range(CYCLES - 1):
        last = cycle(0x0F, TORQUE_PERMILLE)
    out["cycles"] = len(wkcs)
    out["wkc_min"], out["wkc_max"] = min(wkcs), max(wkcs)
    out["position_first"], out["position_last"] = first[2], last[2]
    out["torque_actual"] = last[4]
    out["statusword_cycling"] = last[0]

    # A drive fault (the emulator's SIGRTMIN+1, error code 0x2310) and its reset.
    os.kill(emulator_pid, signal.SIGRTMIN + 1)
    fault = None
    for _ in range(200):
        sw, _, _, _, tq = cycle(0x0F, TORQUE_PERMILLE)
        if sw & 0x0008:
            fault = (sw, tq)
            break
    out["fault_statusword"], out["fault_torque"] = fault if fault else (None, None)
    out["error_code"] = step("0x603F", lambda: u(s.sdo_read(0x603F, 0), "<H"))
    out["error_register"] = step("0x1001", lambda: s.sdo_read(0x1001, 0)[0])
    for _ in range(20):
        cycle(0x0F)
    for _ in range(5):
        cycle(0x80)  # fault reset: the rising edge of bit 7
    after = []
    for cw in (0x06, 0x07, 0x0F):
        for _ in range(20):
            sw, *_ = cycle(cw)
        after.append(sw)
    out["statuswords_after_reset"] = after
    out["error_code_after_reset"] = step("0x603F after", lambda: u(s.sdo_read(0x603F, 0), "<H"))
    master.state = pysoem.INIT_STATE
    master.write_state()


if __name__ == "__main__":
    main()
