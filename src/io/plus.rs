//! PLUS / IGSIO sequence files (`.igs.mha`, `.seq.mha`, `.igs.nrrd`): import tracking data as a recording, export recordings and corrected streams.
