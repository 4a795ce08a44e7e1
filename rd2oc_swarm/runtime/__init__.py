"""The swarm's processes: utilities, the router, the agent starter, the supervisor behind ``launch``, the admin client."""
