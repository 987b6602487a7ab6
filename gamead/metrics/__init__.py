"""gamead.metrics"""
