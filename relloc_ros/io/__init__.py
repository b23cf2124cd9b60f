"""Samples and bags: the sample assembler, the topic contract, bag reader and writer (no rclpy)."""
