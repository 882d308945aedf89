"""pyvisa + pyvisa-py, unmodified, against the firmware in simavr: the idioms of pyvisa's documentation."""
from __future__ import annotations

import signal
import time

import pytest
import pyvisa
import pyvisa_py  # noqa: F401 - the "@py" backend: a test dependency (pyproject [test])

from bubblebox_ctrl.trigger import protocol as P

pytestmark = pytest.mark.firmware


@pytest.fixture
def inst(bbsim):
    sim = bbsim(connect=False)
    time.sleep(0.3)                                     # the MCU boots (an Arduino's bootloader takes longer)
    rm = pyvisa.ResourceManager("@py")
    res = rm.open_resource(f"ASRL{sim.port}::INSTR", baud_rate=P.BAUD, read_termination="\n",
                           write_termination="\n", timeout=3000)
    res.sim = sim
    yield res
    res.close()
    rm.close()


def errors(res) -> list[str]:
    """The documented loop: SYST:ERR? until 0,"No error"."""
    out = []
    while True:
        e = res.query("SYST:ERR?")
        if e.startswith("0,"):
            assert e == '0,"No error"'
            return out
        out.append(e)


def test_documented_idioms(inst):
    inst.write("*RST")
    idn = inst.query("*IDN?")
    assert idn.startswith(f"{P.IDN_MANUFACTURER},{P.IDN_MODEL},")      # not 'OK'
    inst.write("*CLS")
    inst.write("TRIG:FREQ 60")
    assert inst.query("TRIG:FREQ?") == "60"                             # not the IDN string
    assert inst.query_ascii_values("TRIG:FREQ?") == [60.0]
    assert inst.query_ascii_values("LED:WIDT?;DEL?;DUTY?", separator=";") == [0.001, 0.0, 0.25]
    assert inst.query_ascii_values("TRIG:FREQ? MAX") == [250.0]
    inst.write("TRIG:WIDT 200us;:LED:WIDT 2ms")
    assert inst.query_ascii_values("TRIG:WIDT?;:LED:WIDT?", separator=";") == [0.0002, 0.002]
    inst.write("TRIG:FREQ 999")                                          # refused: silent, queued
    inst.write("BOGUS")
    assert inst.query("*ESR?") == "48"
    errs = errors(inst)
    assert errs == ['-222,"Data out of range;TRIG:FREQ 1..250"', '-113,"Undefined header;BOGUS"']
    assert inst.query("TRIG:FREQ?") == "60"
    inst.write("TRIG:BURS 10;:TRIG:STAR")
    assert inst.query("*OPC?") == "1"
    time.sleep(0.2)
    count, t = inst.query_ascii_values("TRIG:LAST?")
    assert count == 10 and t > 0
    assert inst.query("*STB?") == "0" and inst.query("*TST?") == "0"
    assert errors(inst) == []


def test_first_query_after_a_reset_gets_its_own_answer(inst):
    assert inst.query("*IDN?").startswith("BUBBLEBOX,")
    inst.write("TRIG:FREQ 75")
    inst.sim.proc.send_signal(signal.SIGUSR1)                           # DTR pulse / brown-out
    time.sleep(0.1)
    assert inst.query("*IDN?").startswith(f"{P.IDN_MANUFACTURER},{P.IDN_MODEL},")   # not a boot banner
    assert int(inst.query("*ESR?")) & P.ESR["PON"]                       # the reset, as IEEE 488.2 says it
    assert inst.query("TRIG:FREQ?") == "120"                            # unsaved settings are gone
    errs = errors(inst)
    assert len(errs) == 1 and errs[0].startswith('-500,"Power on;reset=')
    inst.write("*RST")
    assert inst.query("*IDN?").startswith("BUBBLEBOX,")


def test_xon_xoff_flow_control_with_pyvisa(bbsim):
    from pyvisa.constants import ControlFlow

    sim = bbsim(connect=False)
    time.sleep(0.3)
    rm = pyvisa.ResourceManager("@py")
    res = rm.open_resource(f"ASRL{sim.port}::INSTR", baud_rate=P.BAUD, read_termination="\n",
                           write_termination="\n", timeout=5000, flow_control=ControlFlow.xon_xoff)
    try:
        res.write("SYST:COMM:SER:PACE XON")
        for i in range(300):                                            # writes without reading: a flood
            res.write("*IDN?;SYST:LINE?")
        got = [res.read() for _ in range(300)]
        n = [int(g.split(";")[1]) for g in got]
        assert n == list(range(n[0], n[0] + 300)) and all(g.startswith("BUBBLEBOX,") for g in got)
        assert [e.split(",")[0] for e in errors(res)] == ["-500"]        # power-on only: nothing lost
    finally:
        res.close()
        rm.close()
