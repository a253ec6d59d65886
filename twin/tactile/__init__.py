"""twin.tactile"""
