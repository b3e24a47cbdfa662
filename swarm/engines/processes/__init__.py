"""engines/processes"""
