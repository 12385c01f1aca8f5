//! Replay: visual inspection in rerun, playback onto the bus at the recorded rate, and plugins.
