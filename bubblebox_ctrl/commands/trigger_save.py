"""`bubblebox-ctrl save`: save the settings to the box's EEPROM (SYST:SAVE)."""
from bubblebox_ctrl.commands._trigger import simple

HELP, add_arguments, run = simple("save", "save the settings to the box's EEPROM (SYST:SAVE)")
