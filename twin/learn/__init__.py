"""twin.learn"""
