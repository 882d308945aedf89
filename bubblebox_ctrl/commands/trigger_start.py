"""`bubblebox-ctrl start`: start triggering (TRIG:STAR)."""
from bubblebox_ctrl.commands._trigger import simple

HELP, add_arguments, run = simple("start", "start triggering (TRIG:STAR)")
