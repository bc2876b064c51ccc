//! The `emcal` binary's command-line face: help, usage errors, failures
//! naming the file, and (once the engine lands) simulate -> fit -> correct
//! -> evaluate end to end.
