"""What the nodes and the launcher share to talk over DDS: QoS, codecs, polling, processes, names, shared memory."""
