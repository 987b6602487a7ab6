"""gamead.sim"""
