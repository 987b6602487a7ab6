"""gamead.data"""
