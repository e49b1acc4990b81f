"""The live Foxglove bridge: a loop's messages to a Foxglove WebSocket server, and the set
points a Foxglove client asks for to the supervisor (``python -m foxglove_bridge``,
``ddc foxglove``)."""
