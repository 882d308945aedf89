"""`bubblebox-ctrl flash`: play the sync-flash pattern on the LEDs (SYNC:FLAS)."""
from bubblebox_ctrl.commands._trigger import simple

HELP, add_arguments, run = simple("flash", "play the sync-flash pattern on the LEDs (SYNC:FLAS)")
