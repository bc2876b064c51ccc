//! UI-agnostic calibration wizard: set-up -> (latency) -> sweep V -> sweep V' -> compute -> review -> save. Events in, effects out; no egui.
