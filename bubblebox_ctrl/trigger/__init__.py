"""The trigger/LED box: the protocol generated from firmware/protocol.toml (`protocol`) and its client (`box`)."""
