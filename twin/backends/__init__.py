"""twin.backends"""
