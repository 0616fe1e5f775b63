# No safety layer: the plain MADDPG baseline.
enabled: false
