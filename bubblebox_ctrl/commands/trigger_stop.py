"""`bubblebox-ctrl stop`: stop after the current frame (TRIG:STOP)."""
from bubblebox_ctrl.commands._trigger import simple

HELP, add_arguments, run = simple("stop", "stop after the current frame (TRIG:STOP)")
