"""twin.control"""
