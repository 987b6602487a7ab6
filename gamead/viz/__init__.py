"""gamead.viz"""
