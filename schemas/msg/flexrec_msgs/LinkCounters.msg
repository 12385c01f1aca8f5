# Figures of one remote host's link (the zenoh hop into the recorder's host) since it started.
# The remote host (device kind), e.g. kinect-pc.
string host
# Samples the link delivered onto the recorder's bus.
uint64 samples
# Bytes received over the link (wire form, after source compression).
uint64 bytes
# Publish-to-forward latency, ms: the recorder host's wall clock at the forward minus the
# remote host's wall clock at its bus publish (includes the two clocks' offset). NaN before
# the first sample.
float64 latency_p50_ms
float64 latency_p99_ms
# Samples that were not a sample (bad header, wrong size, undecodable CDR): skipped.
uint64 malformed
# Samples on a key that names no topic of the link: skipped.
uint64 unknown_topic
# Samples whose sequence number was not newer than the last of their topic: skipped.
uint64 duplicates
# Silences of the link longer than 1 s: the recorder host's wall clock at the last sample
# before each, and how long it lasted, s. The one still going on is not listed yet.
builtin_interfaces/Time[] outage_start
float64[] outage_duration_s
# Seconds since the link last delivered a sample (0 while it flows).
float64 silent_s
