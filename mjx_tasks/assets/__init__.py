"""What the simulator is built from, read without it: the LIBERO export and its scene cache (task specs, init
states, robot constants, compact MJB bundles), carry packs, demo shards. Imports nothing else of the project."""
