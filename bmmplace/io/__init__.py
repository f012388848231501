"""Readers of what robots log: CARMEN / g2o laser logs, image folders, sequences, ROS bags."""
