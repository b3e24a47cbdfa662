"""roles/monitor"""
