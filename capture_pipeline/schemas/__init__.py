"""capture_pipeline/schemas"""
