//! Wires a wizard to live device streams: device threads, bounded channels, a waker, the recording files appended as samples arrive.
