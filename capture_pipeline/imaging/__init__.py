"""capture_pipeline/imaging"""
