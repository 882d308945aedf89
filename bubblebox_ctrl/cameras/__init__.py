"""GigE cameras through Aravis (`aravis`) and Aravis's fake cameras on loopback addresses (`fake`)."""
