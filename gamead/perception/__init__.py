"""gamead.perception"""
