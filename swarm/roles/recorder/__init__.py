"""roles/recorder"""
