"""Onboard runtime: wire messages, Zenoh transport (the process and MAVLink output come next)."""
