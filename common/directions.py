"""The two directions of the loop, named once: netem's config tables, stats and files use these."""

MASTER_TO_SLAVE = "master_to_slave"
"""Control: the master's u, received by the slave."""
SLAVE_TO_MASTER = "slave_to_master"
"""Feedback: the slave model's state, received by the master."""
DIRECTIONS = (MASTER_TO_SLAVE, SLAVE_TO_MASTER)

SENDER = {MASTER_TO_SLAVE: "master", SLAVE_TO_MASTER: "slave"}
RECEIVER = {MASTER_TO_SLAVE: "slave", SLAVE_TO_MASTER: "master"}
LABEL = {MASTER_TO_SLAVE: "m→s", SLAVE_TO_MASTER: "s→m"}
