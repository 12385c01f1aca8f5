# Delivery counters of one stream since the session started.
string topic
# Samples the device published (from its sequence numbers).
uint64 published
# Samples the writer received.
uint64 received
# Sequence numbers missing at the writer (gaps in the device's sequence).
uint64 sequence_gaps
# Samples lost in transport (subscriber buffer overflow).
uint64 transport_dropped
# Samples the writer discarded because it fell behind (bounded camera buffers).
uint64 writer_dropped
# Samples waiting in the writer's queue when this status was taken.
uint32 queue_depth
# False once the publishing device is gone.
bool alive
