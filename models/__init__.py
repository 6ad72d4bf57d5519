"""vismem.models"""
