"""gamead.planning"""
