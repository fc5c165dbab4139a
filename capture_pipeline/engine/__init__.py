"""capture_pipeline/engine"""
