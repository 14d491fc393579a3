# The event-camera network.
name: event
