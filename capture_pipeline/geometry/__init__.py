"""capture_pipeline/geometry"""
