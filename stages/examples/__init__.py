"""Example nodes of your own (stages.user_node); see README, Your own nodes."""
