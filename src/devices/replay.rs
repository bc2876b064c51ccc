//! A recording played back as live devices (for the wizard's "replay a file"
//! choice, the simulated trackers, and tests).
