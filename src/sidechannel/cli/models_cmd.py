"""`sidechannel models`: the size table (filled in below)."""
