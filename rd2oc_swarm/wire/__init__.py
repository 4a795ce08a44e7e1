"""Everything that crosses the network: key expressions, messages and their codecs, signing, the Zenoh configuration."""
