"""The protocol spec, its generated C/Python outputs and the real firmware (in simavr) agree."""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

import pytest

from bubblebox_ctrl.trigger import protocol as P
from firmware_sim import FIRMWARE_DIR

pytestmark = pytest.mark.firmware


def test_generated_outputs_are_up_to_date():
    r = subprocess.run([sys.executable, str(FIRMWARE_DIR / "gen_protocol.py"), "--check"], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr


def test_identity_and_spec_hash(bbsim):
    sim = bbsim()
    assert sim.banner.startswith('-500,"Power on;reset=')   # queued at boot, PON in *ESR?
    assert "cfg=DEFAULT" in sim.banner          # fresh (erased) EEPROM
    idn = sim.query("*IDN?").split(",")
    assert idn[0] == P.IDN_MANUFACTURER and idn[1] == P.IDN_MODEL and idn[3] == P.FIRMWARE_VERSION
    assert sim.query("SYST:PROT?") == f"{P.PROTOCOL_VERSION},{P.SPEC_HASH}"
    assert sim.query("SYST:VERS?") == "1999.0"
    assert sim.query("SYST:ERR?") == '0,"No error"'


def test_every_command_known_and_defaults_match_spec(bbsim):
    sim = bbsim()
    for short, c in P.COMMANDS.items():
        long_form = c.header.upper()
        if c.kind in ("query", "both"):
            for form in (short, long_form, short.lower()):
                r = sim.cmd(form + "?")
                assert not r.startswith("ERR -113"), f"{form}? -> {r}"
        if c.kind == "both" and c.default is not None and c.type != "pace":
            r = sim.query(short + "?")
            if c.type == "bits":
                assert r == c.default
            else:
                assert float(r) == pytest.approx(float(c.default), abs=1e-9), short


def test_limits_from_the_spec_are_enforced(bbsim):
    """Just beyond each spec limit is -222 (out of range, never clamped); the value is left unchanged."""
    sim = bbsim()
    for short, c in P.COMMANDS.items():
        if c.kind != "both" or c.minimum is None or c.type in ("bits", "bool"):
            continue
        before = sim.query(short + "?")
        step = c.resolution or 1
        for bad in (c.maximum + step, c.minimum - step):
            if c.type == "count" and bad < 0:
                bad = -1
            r = sim.cmd(f"{short} {bad!r}")
            assert r.startswith("ERR -222,"), f"{short} {bad} -> {r}"
        assert sim.query(short + "?") == before
    sim.ok("*CLS")
    # the 5 ms hard LED limit, whatever LED:DUTY allows
    sim.ok("TRIG:FREQ 10")
    sim.ok("LED:DUTY 0.5")
    sim.ok("LED:WIDT 5ms")
    assert sim.cmd("LED:WIDT 5.0005ms").startswith("ERR -222,")
    assert sim.query("LED:WIDT?") == "0.005"


def test_inconsistent_combinations_are_rejected_not_clamped(bbsim):
    sim = bbsim()
    sim.ok("LED:WIDT 2ms")                                # 24 % of 8.33 ms, LED:DUTY 0.25
    r = sim.cmd("TRIG:FREQ 150")                          # would be 30 %
    assert r.startswith("ERR -221,") and "LED:DUTY" in r
    assert sim.query("TRIG:FREQ?") == "120" and sim.query("LED:WIDT?") == "0.002"
    r = sim.cmd("TRIG:WIDT 8.3ms")                        # leaves less than the minimum gap before the next frame
    assert r.startswith("ERR -221,")
    r = sim.cmd("LED:DEL 8.3ms")
    assert r.startswith("ERR -221,")
    sim.ok("LED:DUTY 0.31")
    sim.ok("TRIG:FREQ 150")
    assert sim.query("TRIG:FREQ?") == "150"


@pytest.mark.parametrize("text,want", [("100e-6", "0.0001"), ("100us", "0.0001"), ("0.1ms", "0.0001"),
                                       ("100 US", "0.0001"), ("1.5e-4 s", "0.00015"), ("100.3us", "0.0001005")])
def test_numbers_with_scpi_suffixes(bbsim, text, want):
    sim = bbsim()
    sim.ok(f"TRIG:WIDT {text}")
    assert sim.query("TRIG:WIDT?") == want            # the applied value (0.5 us ticks)


def test_frequency_suffixes_and_keywords(bbsim):
    sim = bbsim()
    sim.ok("TRIG:FREQ 0.1kHz")
    assert sim.query("TRIG:FREQ?") == "100"
    sim.ok("TRIG:FREQ 29.97Hz")
    assert sim.query("TRIG:FREQ?") == "29.97"
    sim.ok("TRIG:FREQ MIN")
    assert sim.query("TRIG:FREQ?") == "1"
    sim.ok("TRIG:FREQ DEF")
    assert sim.query("TRIG:FREQ?") == "120"
    assert sim.cmd("TRIG:FREQ 10s").startswith("ERR -131,")
    assert sim.cmd("TRIG:FREQ ten").startswith("ERR -104,")
    assert sim.cmd("TRIG:BURS 2.5").startswith("ERR -224,")
    assert sim.cmd("TRIG:FREQ").startswith("ERR -109,")
    assert sim.cmd("*IDN? now").startswith("ERR -108,")
    assert sim.cmd("TRIG:STAR?").startswith("ERR -113,")


def test_settings_are_silent_errors_only_queued(bbsim):
    """One response line per line with queries, nothing for settings or errors; errors wait in the queue."""
    sim = bbsim()
    cmds = ["*IDN?", "TRIG:FREQ 100", "BOGUS", "TRIG:FREQ?", "", "LED:WIDT 9", "*OPC?", "\r", "TRIG:FREQ?"] * 3
    sim.ser.write("".join(c + "\n" for c in cmds).encode())
    replies = [sim.read_line() for c in cmds if c.strip().endswith("?")]
    sim.ser.timeout = 0.3
    assert sim.ser.readline() == b""                  # nothing more
    assert replies == [P.IDN_MANUFACTURER + ",TRIGGER-LED,0," + P.FIRMWARE_VERSION, "100", "1", "100"] * 3
    sim.ser.timeout = 2.0
    errs = [sim.raw("SYST:ERR?") for _ in range(7)]
    assert [e.split(",")[0] for e in errs] == ["-113", "-222"] * 3 + ["0"]
    assert errs[0] == '-113,"Undefined header;BOGUS"' and errs[1].startswith('-222,"Data out of range;LED:WIDT ')


def test_status_model(bbsim):
    sim = bbsim()
    assert sim.raw("*ESR?") == "0"                    # PON was read by the reset helper
    sim.ser.write(b"BOGUS\nTRIG:FREQ 999\n")
    assert sim.raw("*STB?") == "4"                    # EAV: the error queue is not empty
    assert sim.raw("*ESR?") == "48"                   # command error 32 + execution error 16, then cleared
    assert sim.raw("*ESR?") == "0"
    assert sim.raw("*ESE 16;*SRE 32;*ESE?;*SRE?") == "16;32"
    sim.ser.write(b"TRIG:FREQ 0\n")
    assert sim.raw("*STB?") == "100"                  # EAV 4 + ESB 32 + MSS 64
    assert sim.raw("*CLS;*STB?;SYST:ERR:NEXT?") == '0;0,"No error"'
    assert sim.raw("*TST?") == "0"
    sim.ser.write(b"TRIG:FREQ 2;:TRIG:STAR\n")
    time.sleep(0.1)
    sim.ser.write(b"TRIG:STOP;*OPC\n")               # OPC bit once the stop has completed (end of the frame)
    assert sim.raw("*ESR?") == "0"
    assert sim.raw("*WAI;TRIG:STAT?") == "0"
    assert sim.raw("*ESR?") == "1"
    assert sim.raw("*OPC?;*ESR?") == "1;0"


def test_compound_lines_and_query_keywords(bbsim):
    sim = bbsim()
    assert sim.raw("TRIG:FREQ 120;:LED:WIDT?") == "0.001"     # was a misleading -120
    assert sim.raw("TRIG:FREQ 60;FREQ?;WIDT?;:LED:DUTY?") == "60;0.0005;0.25"
    assert sim.raw("TRIG:FREQ? MAX;FREQ? MIN;FREQ? DEF;:LED:DEL? MIN") == "250;1;120;-0.01"
    assert sim.raw("*IDN?;SYST:ERR?").endswith(';0,"No error"')
    assert sim.raw("SYST:VERS?;SYST:ERR:NEXT?") == '1999.0;0,"No error"'
    assert sim.raw("TRIG:FREQ? 5;*ESR?") == "32"               # -108: no response element for that query
    assert sim.raw("SYST:ERR?").startswith('-108,"Parameter not allowed;TRIG:FREQ')


def test_reset_is_no_line_but_pon_and_a_queued_event(bbsim):
    sim = bbsim()
    sim.ser.timeout = 0.5
    sim.proc.send_signal(signal.SIGUSR1)
    assert sim.ser.readline() == b""                  # nothing unsolicited after a reset
    sim.ser.timeout = 2.0
    assert sim.raw("*IDN?").startswith("BUBBLEBOX,")  # the first query gets its own response
    assert int(sim.raw("*ESR?")) & 128                # PON
    assert re.fullmatch(r'-500,"Power on;reset=(POR|EXT|BOR|WDT|NONE) cfg=DEFAULT"', sim.raw("SYST:ERR?"))


def test_protocol_doc_lists_every_command():
    doc = (FIRMWARE_DIR / "PROTOCOL.md").read_text()
    for short, c in P.COMMANDS.items():
        name = short + ("?" if c.kind == "query" else "")
        assert f"`{name}`" in doc, f"firmware/PROTOCOL.md does not document {name}"
    for code in P.ERRORS:
        assert code == 0 or f"`{code}`" in doc, code
