"""Settings saved with SYST:SAVE survive a reset (DTR pulse) and a power cycle (new simulator process with the
same EEPROM file); a corrupted image is detected by its CRC and reported (-315) with defaults loaded."""
from __future__ import annotations

import binascii
import struct

import pytest

pytestmark = pytest.mark.firmware

SAVED = {"TRIG:FREQ": ("60", "60"), "TRIG:WIDT": ("250us", "0.00025"), "LED:DEL": ("-1.5ms", "-0.0015"),
         "LED:WIDT": ("3ms", "0.003"), "TRIG:BURS": ("12", "12"), "SYNC:PATT": ("10011", "10011"),
         "SYNC:HOLD": ("2", "2"), "LED:DUTY": ("0.3", "0.3")}


def configure(sim):
    for k, (v, _) in SAVED.items():
        sim.ok(f"{k} {v}")
    sim.ok("LED:STAT ON")


def check_saved(sim):
    for k, (_, want) in SAVED.items():
        assert sim.query(k + "?") == want, k
    assert sim.query("LED:STAT?") == "0"            # boot state: LEDs off, whatever was saved


def test_settings_survive_reset_and_power_cycle(bbsim, tmp_path):
    ee = tmp_path / "eeprom.bin"
    sim = bbsim(eeprom=ee)
    assert "cfg=DEFAULT" in sim.banner
    configure(sim)
    sim.ok("SYST:SAVE")
    sim.ok("TRIG:FREQ 30")                           # not saved: lost at reset
    banner = sim.reset()
    assert "cfg=EEPROM" in banner
    check_saved(sim)
    assert sim.query("TRIG:STAT?") == "0"
    sim.stop()
    # power cycle: a new process loads the EEPROM file bbsim wrote at exit
    image = ee.read_bytes()
    assert len(image) == 1024
    sim2 = bbsim(eeprom=ee)
    assert "cfg=EEPROM" in sim2.banner
    check_saved(sim2)
    assert sim2.query("SYST:ERR?") == '0,"No error"'
    # the stored image carries a CRC-16/CCITT-FALSE (checked with Python's own implementation)
    magic, = struct.unpack_from("<H", image, 0)
    assert magic == 0xBB01
    size = image[3]
    n = 4 + size
    crc, = struct.unpack_from("<H", image, n)
    assert crc == binascii.crc_hqx(image[:n], 0xFFFF)


def test_corrupt_eeprom_is_detected_and_defaults_loaded(bbsim, tmp_path):
    ee = tmp_path / "eeprom.bin"
    sim = bbsim(eeprom=ee)
    configure(sim)
    sim.ok("SYST:SAVE")
    sim.stop()
    image = bytearray(ee.read_bytes())
    image[8] ^= 0x01                                  # one bit flipped inside the settings
    ee.write_bytes(bytes(image))
    sim2 = bbsim(eeprom=ee)
    assert "cfg=CRCERR" in sim2.banner
    assert sim2.query("SYST:ERR?").startswith("-315,")
    assert sim2.query("TRIG:FREQ?") == "120" and sim2.query("LED:WIDT?") == "0.001"
