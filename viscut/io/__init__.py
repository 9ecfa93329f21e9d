"""Hardware interfaces: a robot and a camera as typed Protocols, with backends."""
