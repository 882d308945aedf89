"""The bundle's JSON Schema files (package data, read by `bubblebox_cal.bundle.format`)."""
