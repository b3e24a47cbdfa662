"""roles/viewer"""
