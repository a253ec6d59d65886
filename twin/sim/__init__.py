"""twin.sim"""
