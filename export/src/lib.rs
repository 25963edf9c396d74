//! Checkpoint → fixed-point code for the firmware; see the exporter issue.
