# The depth-camera network (TTFS-encoded depth).
name: depth
