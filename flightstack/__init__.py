"""flightstack"""
