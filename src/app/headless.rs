//! Drives the same wizard from the CLI (`emcal run --headless`) with simulated or real devices.
